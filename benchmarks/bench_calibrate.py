"""Speed of ``velheal calibrate``: one 20 s log (issue 10 item 2: at most 60 s of wall time on 2 cores).

Run: ``.venv/bin/python -m benchmarks.bench_calibrate``. The figure that travels between machines is the ratio
to one replay of the same log measured in the same run (the machine is shared and noisy); the wall time is
reported beside it, and the speed-up of the replays advanced in two threads against one. The log is the shipped
20 s step steer with sensor noise (BMW 320i, CommonRoad model).
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("MUJOCO_GL", "disable")

from velheal.models.logio import data_root, read_log
from velheal.sim.calibrate import CANDIDATES, calibrate
from velheal.sim.regen import regenerate
from velheal.sim.simulator import StopConditions

TARGET_WALL_S = 60.0

test = read_log(data_root() / "logs" / "lat2_step_steer_70kph_noisy.parquet")
duration = float(test.frame["t"].iloc[-1] - test.frame["t"].iloc[0])
regenerate(test, [1.0], StopConditions.none())  # compile and warm the caches first
t0 = time.perf_counter()
for _ in range(3):
    regenerate(test, [1.0], StopConditions.none())
replay_s = (time.perf_counter() - t0) / 3
walls: dict[int, list[float]] = {1: [], 2: []}
results = {}
for threads in (1, 2, 1, 2):  # alternated: both see the same phases of a shared host
    t0 = time.perf_counter()
    results[threads] = calibrate([test], test.vehicle, threads=threads)
    walls[threads].append(time.perf_counter() - t0)
cal = results[1]
same = results[1].vehicle == results[2].vehicle and results[1].residuals_after == results[2].residuals_after
wall = min(walls[1])
lines = [
    "# Calibration speed (`benchmarks/bench_calibrate.py`)",
    "",
    f"log: {test.name} ({duration:.1f} s at 40 Hz, {test.vehicle.name}), {len(cal.parameters)} candidates "
    f"(of {len(CANDIDATES)} in the registry; the others are keys this Vehicle does not have yet), "
    f"fitted: {', '.join(cal.fitted) or 'nothing'}",
    f"one replay of the log: {replay_s:.3f} s",
    f"calibration: {wall:.1f} s wall, {cal.n_replays} replays ({wall / replay_s:.0f} replay-times; "
    f"{wall / cal.n_replays / replay_s:.2f} replay-times per replay, batching included)",
    f"target: <= {TARGET_WALL_S:.0f} s wall on 2 cores -> {'met' if wall <= TARGET_WALL_S else 'NOT met'}",
    f"replays in 2 threads (`--workers 2`, the default): {min(walls[2]):.1f} s wall against {wall:.1f} s in one "
    f"(best of 2 each, alternated): {wall / min(walls[2]):.2f}x; the same calibrated car: {same}",
    "",
]
print("\n".join(lines))
out = os.path.join(os.path.dirname(__file__), "results", "bench_calibrate.md")
with open(out, "w") as fh:
    fh.write("\n".join(lines))
