"""Test-suite settings: headless MuJoCo, deterministic hypothesis runs without wall-clock deadlines."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")

from hypothesis import settings

# The machine is noisy and first calls compile numba kernels: no per-example deadline. Derandomised so that
# the same suite gives the same examples everywhere.
settings.register_profile("velheal", deadline=None, derandomize=True, max_examples=100)
settings.load_profile("velheal")
