"""Simulator speed: one vehicle, many vehicles on two processes, against a plain-Python reference integrator.

Run: ``.venv/bin/python -m benchmarks.bench_sim``. Figures are ratios measured in the same run (the machine is
noisy); targets from issue 2: >= 150x real time for one vehicle, >= 600 vehicle-seconds per second in all.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("MUJOCO_GL", "disable")


from velheal.healing.executor import process_pool
from velheal.models.logio import load_vehicle, preset_names
from tools.planar import simulate_planar
from velheal.sim import maneuvers as M
from velheal.sim.simulator import PHYSICS_DT_S, Road, Run, StopConditions, simulate

BATCH = 8


def _runs(n: int) -> list[Run]:
    presets = preset_names()
    out = []
    for i in range(n):
        v = load_vehicle(presets[i % len(presets)])
        man = M.flick(40 + 20 * (i % 4), 60 + 10 * (i % 7)) if i % 2 else M.slalom(60 + 5 * (i % 5), 40.0)
        out.append(Run(v, man, Road.uniform(0.4 + 0.1 * (i % 6)), StopConditions(), name=f"b{i}"))
    return out


def _batch_job(seed: int) -> float:
    """A batch of mixed harsh runs (six vehicles, flicks that stop early beside full slaloms)."""
    runs = _runs(BATCH * (seed + 1))[BATCH * seed:]
    res = simulate(runs)
    return float(sum(len(r.frame) * 0.025 for r in res))


def _library_job(seed: int) -> float:
    """A batch as the base library and regeneration run them: one vehicle, runs of similar length."""
    v = load_vehicle(preset_names()[seed % 6])
    runs = [Run(v, M.lane_change(50 + 5 * i, 40.0 + 5 * i), Road.uniform(0.9), name=f"l{i}") for i in range(16)]
    res = simulate(runs)
    return float(sum(len(r.frame) * 0.025 for r in res))


def main() -> None:
    v = load_vehicle("chevrolet_equinox")
    simulate(Run(v, M.straight(80, 1.0)))  # compile / load the cached kernel
    man = M.slalom(80, 40.0, 0.5, 28)  # 60 s
    t = time.perf_counter()
    res = simulate(Run(v, man, Road.uniform(0.9)))
    wall = time.perf_counter() - t
    sim_s = len(res.frame) * 0.025
    single = sim_s / wall

    f = res.frame[res.frame.t < 10.0]
    t = time.perf_counter()
    simulate_planar(v, f.t.to_numpy(), f.swa.to_numpy(), 0.9, 80 / 3.6)
    ref = 10.0 / (time.perf_counter() - t)

    n_jobs = 8
    with process_pool(2) as pool:
        list(pool.map(_batch_job, range(2)))  # warm the workers
        t = time.perf_counter()
        veh_s = sum(pool.map(_batch_job, range(n_jobs)))
        wall_agg = time.perf_counter() - t
    aggregate = veh_s / wall_agg
    with process_pool(2) as pool:
        list(pool.map(_library_job, range(12)))  # warm: kernels loaded, models compiled per vehicle
        t = time.perf_counter()
        lib_s = sum(pool.map(_library_job, range(24)))
        lib_rate = lib_s / (time.perf_counter() - t)

    print(f"physics step {PHYSICS_DT_S * 1e3:.2f} ms, {os.cpu_count()} cores")
    print(f"{'case':52s} {'figure':>14s} {'target':>8s}")
    print(f"{'one vehicle, 60 s slalom (x real time)':52s} {single:14.0f} {'>=150':>8s}")
    print(f"{'plain-Python reference: planar two-track, solve_ivp':52s} {ref:14.1f}")
    print(f"{'  ratio MuJoCo kernel / reference':52s} {single / ref:14.0f}")
    print(f"{f'{n_jobs} batches of {BATCH} harsh runs, 2 processes (veh-s/s)':52s} {aggregate:14.0f} {'>=600':>8s}")
    print(f"{'  vehicle-seconds simulated':52s} {veh_s:14.0f}")
    print(f"{'24 batches of 16 lane changes, 2 processes (veh-s/s)':52s} {lib_rate:14.0f} {'>=600':>8s}")
    print(f"{'  vehicle-seconds simulated':52s} {lib_s:14.0f}")


if __name__ == "__main__":
    main()
