"""Simulator speed: one vehicle, many vehicles on two processes, against a plain-Python reference integrator;
the default sweep's 320 runs through refilling batches against fixed batches of 8 (stopped slots frozen, the
path before issue 14), on the same two warm processes, alternated; where a vehicle-step's time goes (MuJoCo's
mj_step1 + mj_step2, our compiled code, Python); and ``velheal sweep`` end to end, process start included.

Run: ``.venv/bin/python -m benchmarks.bench_sim [--sweep-only | --against REV]`` (``--against ae769e1``: the
sweep and regen commands of that git revision and of this tree, alternated on the same host load, wall and CPU). Figures are ratios measured in the same run
(the machine is noisy); targets from issue 2: >= 150x real time for one vehicle, >= 600 vehicle-seconds per
second in all; issue 14: mixed harsh sweeps >= 900 vehicle-seconds per second, the default sweep <= 4 s.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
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


def _sweep_runs(specs) -> list[Run]:
    from velheal.healing.sweep import SweepSpec

    spec = SweepSpec()
    vehicle, driver = spec.resolved_vehicle(), spec.driver()
    return [Run(vehicle, r.build(), Road.uniform(r.mu), spec.stops, driver, r.id) for r in specs]


def _fixed_job(specs) -> tuple[float, float]:
    """One fixed batch of the old sweep: all its runs at once, a stopped run's slot frozen until the last ends.
    Returns the vehicle-seconds and the worker's CPU seconds."""
    cpu = time.process_time()
    res = simulate(_sweep_runs(specs))
    return float(sum(len(r.frame) * 0.025 for r in res)), time.process_time() - cpu


def _refill_job(specs) -> tuple[float, float]:
    """One queue of the sweep through a refilling batch of 8 slots (vehicle-seconds, CPU seconds)."""
    cpu = time.process_time()
    res = simulate(_sweep_runs(specs), slots=BATCH)
    return float(sum(len(r.frame) * 0.025 for r in res)), time.process_time() - cpu


def _old_batches(specs, size):
    """The sweep's former fixed partition: flicks together, acceleration in turn by slope then crossing speed."""
    from velheal.healing.sweep import AIT, FLICK

    def key(r):
        return (r.maneuver != FLICK, r.slope_mps2 if r.maneuver == AIT else 0.0, r.speed_kph, r.mu, r.level)

    ordered = sorted(specs, key=key)
    return [ordered[i:i + size] for i in range(0, len(ordered), size)]


def sweep_paths(passes: int = 2) -> dict:
    """The default grid through both paths on one pool of 2 warm processes, alternated, best of ``passes``:
    (vehicle-seconds, per second of wall time, per CPU second of the workers). On a shared host the wall-time
    rate follows the other users' load; the CPU rate much less."""
    from velheal.healing.sweep import grid, work_units

    specs = grid()
    fixed, units = _old_batches(specs, BATCH), work_units(specs, 4)
    best = {"fixed": (0.0, 0.0, 0.0), "refill": (0.0, 0.0, 0.0)}
    with process_pool(2) as pool:
        list(pool.map(_refill_job, [specs[:2], specs[2:4]]))  # warm: kernels loaded
        for _ in range(passes):
            for name, fn, work in (("fixed", _fixed_job, fixed), ("refill", _refill_job, units)):
                t = time.perf_counter()
                done = list(pool.map(fn, work))
                wall = time.perf_counter() - t
                veh_s, cpu = sum(d[0] for d in done), sum(d[1] for d in done)
                best[name] = (veh_s, max(best[name][1], veh_s / wall), max(best[name][2], veh_s / cpu))
    return best


def slot_occupancy(table, slots: int = BATCH, workers: int = 2) -> dict:
    """Machine-independent: of the slot-steps MuJoCo computes, the share that advance a running vehicle, from
    each run's actual length (runs.csv), for the fixed batches and for the refilling queues (each queue's slots
    take its runs longest first, as ``simulate`` orders them; queues go to the first free worker)."""
    import heapq

    from velheal.healing.sweep import expected_duration_s, grid, work_units

    specs = grid()
    n = dict(zip(table["id"], table["n_samples"].astype(int)))
    useful = sum(n.values())
    fixed = sum(slots * max(n[r.id] for r in b) for b in _old_batches(specs, slots))

    def makespan(unit):
        free = [0] * slots
        for r in sorted(unit, key=lambda r: -expected_duration_s(r)):
            heapq.heappush(free, heapq.heappop(free) + n[r.id])
        return max(free)

    spans = [makespan(u) for u in work_units(specs, 2 * workers)]
    busy = [0] * workers
    for s in spans:
        busy[busy.index(min(busy))] += s
    return {"fixed": useful / fixed, "refill": useful / (slots * sum(spans)),
            "balance": useful / (slots * workers * max(busy))}


def sweep_command() -> dict:
    """``velheal sweep`` with the default grid into a new folder, as a user runs it (a fresh process, 2 workers)."""
    exe = os.path.join(os.path.dirname(sys.executable), "velheal")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        done = subprocess.run([exe, "sweep", "--out", os.path.join(tmp, "sweep"), "--quiet"], check=True,
                              capture_output=True, text=True)
        wall = time.perf_counter() - t
        import pandas as pd

        table = pd.read_csv(os.path.join(tmp, "sweep", "runs.csv"))
    return {"wall_s": wall, "line": done.stdout.strip().splitlines()[-1], "occupancy": slot_occupancy(table)}


def regen_command(passes: int = 3) -> dict:
    """``velheal regen`` of the shipped 20 s step steer at its 4 default frictions, a fresh process each pass:
    best wall time, and the simulated vehicle-seconds over it (x real time, process start included)."""
    from velheal.models.logio import data_root

    exe = os.path.join(os.path.dirname(sys.executable), "velheal")
    log = data_root() / "logs" / "lat2_step_steer_70kph_noisy.parquet"
    best = math.inf
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(passes):
            t = time.perf_counter()
            subprocess.run([exe, "regen", str(log), "--out", os.path.join(tmp, str(i)), "--quiet"], check=True,
                           capture_output=True)
            best = min(best, time.perf_counter() - t)
    n = len(__import__("pandas").read_parquet(log, columns=["t"]))
    sim_s = 4 * n * 0.025
    return {"wall_s": best, "sim_s": sim_s, "x_real_time": sim_s / best}


def _children_cpu_s() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _adopt_descendants() -> bool:
    """Linux: make this process the subreaper of its descendants (``prctl(PR_SET_CHILD_SUBREAPER)``), so that
    a command's fork server and resource tracker, which end a moment after the command, are reaped here and
    their CPU time (the server's includes its workers') is counted. Returns whether it took."""
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _reap_descendants(timeout_s: float = 10.0) -> None:
    """Wait (up to ``timeout_s``) for every process this one adopted or started to end."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            time.sleep(0.01)


def _run_timed(argv: list[str], env: dict | None = None, cwd: str | None = None) -> tuple[float, float, str]:
    """(wall s, CPU s of the process and all its workers, last line of its output) of one fresh command. The
    wall time ends with the command; its CPU time includes the processes that outlive it by a moment (its pool's
    fork server, whose workers' time it holds), adopted and reaped (:func:`_adopt_descendants`)."""
    _adopt_descendants()
    cpu, t = _children_cpu_s(), time.perf_counter()
    done = subprocess.run(argv, check=True, capture_output=True, text=True, env=env, cwd=cwd)
    wall = time.perf_counter() - t
    _reap_descendants()
    return wall, _children_cpu_s() - cpu, (done.stdout.strip().splitlines() or [""])[-1]


def against_revision(rev: str, passes: int = 2) -> dict:
    """``velheal sweep`` (default grid) and ``velheal regen`` (20 s log, 4 frictions) of git revision ``rev`` and
    of this tree, as fresh processes, alternated (baseline, this, baseline, this, ...) so that both see the same
    host load: best wall time and best CPU time (the process and its workers) of each, and their ratios. The
    revision is unpacked (``git archive``) into a temporary folder that is imported as ``velheal`` through
    ``PYTHONPATH``; a first untimed regen compiles (or loads) its step loop."""
    from velheal.models.logio import data_root

    log = str(data_root() / "logs" / "lat2_step_steer_70kph_noisy.parquet")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "pkg", "velheal")
        os.makedirs(src)
        archive = subprocess.run(["git", "archive", rev], cwd=root, check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", src], input=archive, check=True)
        envs = {"baseline": {**os.environ, "PYTHONPATH": os.path.join(tmp, "pkg")}, "this": dict(os.environ)}
        cmds = {"sweep": lambda out: [sys.executable, "-m", "velheal", "sweep", "--out", out, "--quiet"],
                "regen": lambda out: [sys.executable, "-m", "velheal", "regen", log, "--out", out, "--quiet"]}
        for name, env in envs.items():  # compile or load each side's step loop, untimed
            _run_timed(cmds["regen"](os.path.join(tmp, f"warm_{name}")), env, tmp)
        best = {(c, n): (math.inf, math.inf, "") for c in cmds for n in envs}
        k = 0
        for _ in range(passes):
            for c in ("sweep", "regen", "regen"):
                for n, env in envs.items():
                    k += 1
                    wall, cpu, line = _run_timed(cmds[c](os.path.join(tmp, f"out{k}")), env, tmp)
                    w0, c0, l0 = best[(c, n)]
                    best[(c, n)] = (min(w0, wall), min(c0, cpu), line if wall < w0 else l0)
    return best


def report_against(rev: str) -> None:
    best = against_revision(rev)
    print(f"against {rev} (fresh processes, alternated; best of 2 sweeps and 4 regens each)")
    print(f"{'':40s} {'baseline':>10s} {'this':>10s} {'ratio':>7s}")
    for c, what in (("sweep", "velheal sweep, 320 runs"), ("regen", "velheal regen, 20 s log x 4 mu")):
        (wb, cb, _), (wt, ct, line) = best[(c, "baseline")], best[(c, "this")]
        print(f"{what + ', wall s':40s} {wb:10.2f} {wt:10.2f} {wb / wt:7.2f}")
        print(f"{what + ', CPU s (all processes)':40s} {cb:10.2f} {ct:10.2f} {cb / ct:7.2f}")
        if c == "sweep":
            print(f"  3558 vehicle-seconds: {3558 / wb:.0f} -> {3558 / wt:.0f} per second of wall time, "
                  f"{3558 / cb:.0f} -> {3558 / ct:.0f} per CPU second; its last line: {line}")
        else:
            print(f"  80 simulated seconds: {80 / wb:.0f}x -> {80 / wt:.0f}x real time (wall), "
                  f"{80 / cb:.0f}x -> {80 / ct:.0f}x per CPU second")


def step_breakdown(n: int = 8, seconds: float = 20.0) -> dict:
    """Per vehicle-step (us of this thread's CPU time, steadier than wall time on a shared host): the whole
    simulate() call, the compiled loop, and MuJoCo's two calls alone in a compiled loop on the same model (no
    forces: MuJoCo's cost hardly depends on the state)."""
    import numba

    from velheal.sim import kernel as K
    from velheal.sim.model import build

    @numba.njit
    def mj_only(mp, dp, n_steps):
        for _ in range(n_steps):
            K._mj_step1(mp, dp)
            K._mj_step2(mp, dp)

    v = load_vehicle("chevrolet_equinox")
    runs = [Run(v, M.slalom(60 + 5 * i, 40.0, 0.5, seconds), Road.uniform(0.9), name=f"s{i}") for i in range(n)]
    simulate(runs[:1])
    loop = {"t": 0.0}
    real = K.run

    def timed(*a):
        t = time.thread_time()
        out = real(*a)
        loop["t"] += time.thread_time() - t
        return out

    timed.signatures = real.signatures  # compiled already: no compile notice
    K.run = timed
    try:
        t = time.thread_time()
        res = simulate(runs)
        total = time.thread_time() - t
    finally:
        K.run = real
    steps = sum(len(r.frame) for r in res) * round(0.025 / PHYSICS_DT_S)
    model, data, _ = build([v] * n, PHYSICS_DT_S)
    k = steps // n
    mj_only(model._address, data._address, 10)
    t = time.thread_time()
    mj_only(model._address, data._address, k)
    mj = time.thread_time() - t
    us = 1e6 / steps
    return {"total": total * us, "loop": loop["t"] * us, "mujoco": mj * us, "ours": (loop["t"] - mj) * us,
            "python": (total - loop["t"]) * us}


def report_sweep() -> None:
    paths = sweep_paths()
    b = step_breakdown()
    cmd = sweep_command()
    rg = regen_command()
    (fv, fr, fc), (rv, rr, rc) = paths["fixed"], paths["refill"]
    print(f"{'default sweep, 320 runs, 2 processes (veh-s/s)':52s} {'wall':>8s} {'per CPU-s':>10s} {'target':>8s}")
    print(f"{'  fixed batches of 8 (stopped slots frozen)':52s} {fr:8.0f} {fc:10.0f}")
    print(f"{'  refilling batches of 8 slots, 4 queues':52s} {rr:8.0f} {rc:10.0f} {'>=900':>8s}")
    print(f"{'  ratio refilling / fixed':52s} {rr / fr:8.2f} {rc / fc:10.2f}")
    print(f"{'  vehicle-seconds simulated (each path)':52s} {rv:8.0f}")
    occ = cmd["occupancy"]
    print(f"  slot-steps that advance a running vehicle: fixed {occ['fixed']:.2f}, refilling {occ['refill']:.2f}; "
          f"2 workers busy {occ['balance']:.2f} of the sweep")
    print(f"{'velheal sweep, defaults, fresh process (wall s)':52s} {cmd['wall_s']:14.1f} {'<=4':>8s}")
    print(f"  its last line: {cmd['line']}")
    print(f"{'velheal regen, 20 s log at 4 frictions (x real time)':52s} {rg['x_real_time']:14.0f} {'>=100':>8s}")
    print(f"  best of 3 fresh processes: {rg['wall_s']:.2f} s for {rg['sim_s']:.0f} simulated s")
    print(f"one vehicle-step in a batch of 8 (us): simulate() {b['total']:.2f} = compiled loop {b['loop']:.2f} "
          f"(MuJoCo mj_step1+2 {b['mujoco']:.2f}, our numba code {b['ours']:.2f}) + Python {b['python']:.2f}")


def main() -> None:
    print(f"uptime: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} (load average 1, 5 min), {os.cpu_count()} cores")
    if "--against" in sys.argv:
        report_against(sys.argv[sys.argv.index("--against") + 1])
        b = step_breakdown()
        print(f"one vehicle-step in a batch of 8 (us of CPU): simulate() {b['total']:.2f} = compiled loop "
              f"{b['loop']:.2f} (MuJoCo mj_step1+2 {b['mujoco']:.2f}, our numba code {b['ours']:.2f}) + Python "
              f"{b['python']:.2f}")
        print(f"uptime: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} (load average 1, 5 min)")
        return
    report_sweep()
    if "--sweep-only" in sys.argv:
        return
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
