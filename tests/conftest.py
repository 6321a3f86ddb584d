"""Test-suite settings: headless MuJoCo, deterministic hypothesis runs without wall-clock deadlines."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")

from hypothesis import settings

# The machine is noisy and first calls compile numba kernels: no per-example deadline. Derandomised so that
# the same suite gives the same examples everywhere.
settings.register_profile("velheal", deadline=None, derandomize=True, max_examples=100)
settings.load_profile("velheal")


import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _collector_unfrozen():
    """A test that runs a comparison in this process leaves what survived it frozen for the collector
    (``pipelines.compare.release_memory``, meant for a worker's lifetime): the next test starts unfrozen."""
    yield
    gc.unfreeze()


@pytest.fixture(autouse=True)
def _blas_threads_restored():
    """A simulation command run in this process gives OpenBLAS one thread for its processes
    (``cli._one_blas_thread``): the next test sees the environment as it was."""
    before = os.environ.get("OPENBLAS_NUM_THREADS")
    yield
    if before is None:
        os.environ.pop("OPENBLAS_NUM_THREADS", None)
    else:
        os.environ["OPENBLAS_NUM_THREADS"] = before
