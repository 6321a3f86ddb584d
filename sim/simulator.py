"""Running the MuJoCo vehicle: runs, roads, drivers, stop conditions, and 40 Hz logged-test output.

``simulate(runs, slots=N)`` puts N copies of a vehicle into one compiled model (they do not interact) and
advances them together in the compiled loop of ``sim.kernel``; a slot whose run is over (a stop condition, the
end of its run, divergence) takes the next waiting run at once, reset in place, so N keep running until the
queue is empty; the runs that were in a model MuJoCo itself had to reset are re-run alone, so one diverging
vehicle never spoils the others. Results are DataFrames with the contract's logged-test columns plus sideslip, slip
angles and ratios, per-wheel F_z, F_x, F_y, mu, and the stop reason; on a tilted road (``Road.tilt``) also
``bank_rad`` and ``grade_rad``, and ``ax``, ``ay`` are then the accelerometer's specific force.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence

import numpy as np

from velheal.models.vehicle import Vehicle

from . import kernel as K
from .runs import (CHANNELS, MAX_TILT_RAD, SAMPLE_DT_S, DriverSettings, Road, Run,  # noqa: F401 (its names)
                   SimResult, StopConditions, road_specific_force)

_NOTICE = {"given": False}
_BUILD_LOCK = threading.Lock()


def kernel_cached() -> bool | None:
    """Whether numba holds a build of the step loop on disk for the current source (None: unknown layout of
    another numba's cache). A stale build (the code changed since) counts as none: it is compiled again."""
    try:
        return bool(K.run._cache._cache_file._load_index())
    except Exception:  # another numba's cache layout, or a damaged index: say nothing rather than guess
        return None


def warm_kernel() -> None:
    """Have the step loop in this process by a tiny run: loaded from numba's disk cache, or compiled (and cached)
    when there is no build there."""
    from velheal.models.logio import load_vehicle

    from .maneuvers import straight

    simulate(Run(load_vehicle("chevrolet_equinox"), straight(30.0, 0.05)))


def load_cached_kernel() -> bool:
    """Load the step loop's build from numba's disk cache into this process, never compiling it (a fork server
    then hands it to every worker forked from it). Returns whether it was loaded."""
    if K.run.signatures:
        return True
    if kernel_cached() is not True:
        return False
    warm_kernel()
    return True


def load_or_compile_kernel() -> bool:
    """Have the step loop in this process: loaded from numba's disk cache, or, when there is none, compiled (and
    cached, :func:`compile_notice` said) unless another process is compiling it now, in which case this returns
    at once and False: its caller waits for that process (a pool's workers at start-up: one compiles, the
    others are free for other start-up work, and load the build when they first simulate). The processes agree
    through a lock file in the package's cache folder (``models.diskcache.CACHE_ROOT``); where it cannot be
    made, this process compiles."""
    if load_cached_kernel():
        return True
    import contextlib

    from velheal.models.diskcache import CACHE_ROOT

    try:
        import fcntl

        CACHE_ROOT.mkdir(parents=True, exist_ok=True)
        lock = open(CACHE_ROOT / "step-loop-compile.lock", "a+b")  # noqa: SIM115 (held until compiled)
    except (ImportError, OSError):
        lock = None
    with lock if lock is not None else contextlib.nullcontext():
        if lock is not None:
            try:
                fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
        if load_cached_kernel():  # another process finished compiling it meanwhile
            return True
        compile_notice()
        warm_kernel()
    return True


def compile_notice(stream=None) -> bool:
    """Say once, on stderr, that the step loop is being compiled: true when numba has no cached build of it on
    disk for this source (the first run after install, or after a change of the code); the build is then cached
    for every later process. Returns whether the notice was given now."""
    import sys

    if _NOTICE["given"] or K.run.signatures or kernel_cached() is not False:
        return False
    _NOTICE["given"] = True
    print("velheal: compiling the simulator's step loop (once after install; about 15 s on 2 cores) ...",
          file=stream or sys.stderr, flush=True)
    return True


from .maneuvers import KPH
from .model import build, unloaded_radius_m

PHYSICS_DT_S = 0.0025  # 400 Hz: converged in flicks, on ice and at standstill (5 ms is not; see benchmarks)
INPUT_DT_S = 0.005  # inputs are tabulated at 200 Hz and interpolated linearly inside the loop


def _vehicle_params(run: Run) -> np.ndarray:
    v, d, s = run.vehicle, run.driver, run.stops
    p = np.zeros(K.NP)
    fz_f, fz_r = v.static_wheel_load_n
    r0f, r0r = unloaded_radius_m(v)
    arb_f, arb_r = v.anti_roll_stiffness_n_per_m
    p[K.P_MASS], p[K.P_RE], p[K.P_SR] = v.mass_kg, v.wheel_radius_m, v.steering_ratio
    p[K.P_KT], p[K.P_CT] = v.tire_vertical_stiffness_n_per_m, v.tire_vertical_damping_ns_per_m
    p[K.P_R0F], p[K.P_R0R] = r0f, r0r
    p[K.P_CAF], p[K.P_CAR] = v.c_alpha_front_n_per_rad, v.c_alpha_rear_n_per_rad
    p[K.P_FZF], p[K.P_FZR], p[K.P_FZ0] = fz_f, fz_r, v.tire_nominal_load_n
    p[K.P_CK] = v.c_kappa_n
    theta_f, theta_r = v.suspension_axis_angle_rad
    p[K.P_ARBF], p[K.P_ARBR] = arb_f * math.cos(theta_f) ** 2, arb_r * math.cos(theta_r) ** 2  # along the slides
    p[K.P_TDRIVE], p[K.P_POWER], p[K.P_TBRAKE] = v.max_drive_torque_nm, v.max_power_w, v.max_brake_torque_nm
    p[K.P_DSPLIT], p[K.P_BSPLIT] = v.drive_split_front, v.brake_split_front
    p[K.P_FRR], p[K.P_CDA] = v.rolling_resistance, v.drag_area_m2
    rate = d.steer_rate_limit_deg_s
    p[K.P_STEER_RATE] = math.radians(rate) / v.steering_ratio if rate else (v.steer_rate_limit_rad_s or 0.0)
    p[K.P_KP], p[K.P_KI], p[K.P_KD] = d.kp, d.ki, d.kd
    p[K.P_TC], p[K.P_ABS] = float(d.traction_control), float(d.abs)
    p[K.P_SLIP_ON], p[K.P_SLIP_BAND] = d.slip_on, d.slip_band
    p[K.P_STOP_VX] = s.vx_max_kph * KPH if s.vx_max_kph is not None else 1e9
    p[K.P_STOP_VY] = s.vy_max_kph * KPH if s.vy_max_kph is not None else 1e9
    p[K.P_STOP_R] = math.radians(s.yaw_rate_max_deg_s) if s.yaw_rate_max_deg_s is not None else 1e9
    p[K.P_STOP_FZ] = float(s.wheel_lift)
    p[K.P_END_T] = run.maneuver.duration_s
    p[K.P_IW] = v.wheel_inertia_kgm2
    p[K.P_PKY2], p[K.P_MU_LOAD], p[K.P_SHAPE] = v.c_alpha_peak_load_ratio, v.friction_load_sensitivity, v.fiala_shape
    p[K.P_REF] = K.REF_SPRUNG_CG if v.reference_point == "sprung_cg" else K.REF_CG
    p[K.P_STEER_LAG] = v.steer_lag_s
    p[K.P_ROLL_STEER_F], p[K.P_ROLL_STEER_R] = v.roll_steer_front, v.roll_steer_rear
    p[K.P_COUPLING] = v.combined_slip_coupling
    p[K.P_TILT] = 0.0 if run.road.is_level else 1.0
    return p


def _inputs(run: Run, n_in: int) -> np.ndarray:
    t = np.arange(n_in) * INPUT_DT_S
    inp = np.zeros((n_in, K.NIN))
    inp[:, K.IN_SWA] = run.maneuver.swa(t)
    vx = run.maneuver.vx(t)
    inp[:, K.IN_VX] = vx
    # feed-forward acceleration of the target, smoothed over 0.1 s so that sampled profiles do not chatter
    dv = np.gradient(vx, INPUT_DT_S)
    w = max(1, int(round(0.1 / INPUT_DT_S)))
    kernel = np.ones(w) / w
    inp[:, K.IN_DVX] = np.convolve(np.pad(dv, (w // 2, w - 1 - w // 2), mode="edge"), kernel, mode="valid")
    inp[:, K.IN_MU:K.IN_MU + 4] = run.road.mu(t)
    if not run.road.is_level:
        bank, grade = run.road.bank_grade(t)
        inp[:, K.IN_BANK], inp[:, K.IN_GRADE] = bank, grade
        inp[:, K.IN_DVX] += K.G * np.sin(grade)  # the driver sees the hill: g sin(theta) in the feed-forward
    return inp


def _n_steps(run: Run, dt: float) -> int:
    return int(math.floor(run.maneuver.duration_s / dt + 1e-9)) + 1


def _n_inputs(run: Run) -> int:
    return int(math.ceil(run.maneuver.duration_s / INPUT_DT_S)) + 2


_WARNINGS = ("mjWARN_BADQACC", "mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADCTRL")


def _was_reset(data) -> bool:
    """Whether MuJoCo reset ``data`` for an instability since the last call (its warning counters, which a
    reset clears and then sets again, so they are cleared here too)."""
    import mujoco

    seen = False
    for w in _WARNINGS:
        stat = data.warning[getattr(mujoco.mjtWarning, w)]
        if stat.number > 0:
            seen = True
            stat.number = 0
    return seen


def _run_queue(runs: Sequence[Run], dt: float, n_slots: int) -> tuple[list[SimResult | None], list[int]]:
    """Simulate ``runs`` in one compiled model of ``n_slots`` vehicles (all the runs' own vehicles when there are
    as many slots as runs; else copies of the one vehicle they share).

    A slot whose run is over (stop condition, end of its run, divergence) takes the next waiting run at once:
    that vehicle's positions, velocities, applied forces, controller state, inputs and output rows are reset in
    place (the model is never rebuilt), and its run counts time from that step. Vehicles do not interact and
    MuJoCo's step has no memory beyond positions, velocities and applied forces, so every run gives the same
    bytes as alone. Returns the results in the order of ``runs`` and the indices of the runs that were in the
    model when MuJoCo reset it for an instability (their results hold what they recorded until then: the caller
    re-runs them alone).
    """
    import mujoco

    n = min(n_slots, len(runs))
    if n < len(runs) and any(r.vehicle != runs[0].vehicle for r in runs):
        raise ValueError("a refilling batch simulates one vehicle: group the runs by vehicle")
    with _BUILD_LOCK:  # mjcf and MuJoCo's XML compiler, one model at a time
        model, data, lay = build([r.vehicle for r in runs[:n]], dt)
    k_sample = int(round(SAMPLE_DT_S / dt))
    if abs(k_sample * dt - SAMPLE_DT_S) > 1e-12:
        raise ValueError(f"physics step {dt} s does not divide the 25 ms sample period")
    steps = [_n_steps(r, dt) for r in runs]
    n_in = max(_n_inputs(r) for r in runs)
    n_out = (max(steps) - 1) // k_sample + 1
    idx = np.full((n, K.NI), -1, dtype=np.int64)
    for i in range(n):
        idx[i, K.I_CHASSIS] = lay.chassis_body[i]
        idx[i, K.I_ROOT] = model.body_rootid[lay.chassis_body[i]]
        idx[i, K.I_FREE_QPOS], idx[i, K.I_FREE_DOF] = lay.free_qpos[i], lay.free_dof[i]
        idx[i, K.I_CARRIER:K.I_CARRIER + 4] = lay.carrier_body[i]
        idx[i, K.I_WHEEL:K.I_WHEEL + 4] = lay.wheel_body[i]
        idx[i, K.I_SUSP_DOF:K.I_SUSP_DOF + 4] = lay.susp_dof[i]
        idx[i, K.I_SUSP_QPOS:K.I_SUSP_QPOS + 4] = lay.susp_qpos[i]
        idx[i, K.I_SPIN_DOF:K.I_SPIN_DOF + 4] = lay.spin_dof[i]
        idx[i, K.I_STEER_DOF:K.I_STEER_DOF + 4] = lay.steer_dof[i]
        idx[i, K.I_STEER_QPOS:K.I_STEER_QPOS + 4] = lay.steer_qpos[i]
        idx[i, K.I_QPOS0:K.I_QPOS1 + 1] = lay.qpos_range[i]
        idx[i, K.I_DOF0:K.I_DOF1 + 1] = lay.dof_range[i]
        idx[i, K.I_SUSP_JNT:K.I_SUSP_JNT + 4] = model.dof_jntid[lay.susp_dof[i]]
        idx[i, K.I_STEER_JNT:K.I_STEER_JNT + 2] = model.dof_jntid[lay.steer_dof[i, :2]]
    # bodies of vehicle i: from its attachment body to the next one's
    roots = [int(model.body_rootid[b]) for b in lay.chassis_body]
    body_range = np.array([[roots[i], roots[i + 1] if i + 1 < n else model.nbody] for i in range(n)],
                          dtype=np.int64)
    b = K.Batch(body_range, idx, np.zeros((n, K.NP)), np.ones((n, K.NS)), np.zeros((n, n_in, K.NIN)),
                np.full((n, n_out, K.NCH), np.nan), data.qpos.copy(), np.zeros(n, dtype=np.int64),
                np.zeros(n, dtype=np.int64))
    mj = K.MjArrays(data.xpos, data.xmat, data.xipos, data.cvel, data.subtree_com, data.qpos, data.qvel,
                    data.qacc, data.xaxis, data.xanchor, data.qfrc_applied)
    slot_run = [-1] * n
    done: list[tuple[int, np.ndarray, np.ndarray]] = []
    lost: list[int] = []

    def load(i: int, j: int, step: int) -> None:
        """Slot ``i`` takes run ``j`` at global ``step``: rolling straight at the target's initial speed,
        wheels free-rolling, steering set, nothing applied."""
        r = runs[j]
        q0, q1 = lay.qpos_range[i]
        d0, d1 = lay.dof_range[i]
        data.qpos[q0:q1] = model.qpos0[q0:q1]
        data.qvel[d0:d1] = 0.0
        data.qfrc_applied[d0:d1] = 0.0
        data.xfrc_applied[body_range[i, 0]:body_range[i, 1]] = 0.0
        m = _n_inputs(r)
        b.inp[i, :m] = _inputs(r, m)  # the run's own table, as alone (the smoothing at its end included)
        b.inp[i, m:] = b.inp[i, m - 1]
        b.vp[i] = _vehicle_params(r)
        b.vp[i, K.P_M_CHASSIS] = model.body_mass[lay.chassis_body[i]]
        b.vp[i, K.P_M_CARRIER] = model.body_mass[lay.carrier_body[i, 0]]
        b.vp[i, K.P_M_WHEEL] = model.body_mass[lay.wheel_body[i, 0]]
        b.vs[i] = 0.0
        b.out[i] = np.nan
        v0 = float(b.inp[i, 0, K.IN_VX])
        data.qvel[lay.free_dof[i]] = v0
        for c in range(4):
            data.qvel[lay.spin_dof[i, c]] = v0 / r.vehicle.wheel_radius_m
        delta0 = float(b.inp[i, 0, K.IN_SWA]) / r.vehicle.steering_ratio
        b.vs[i, K.S_DELTA] = b.vs[i, K.S_STEER] = delta0
        for c in range(2):
            data.qpos[lay.steer_qpos[i, c]] = delta0
        b.freeze_qpos[q0:q1] = data.qpos[q0:q1]
        b.start[i] = step
        b.n_steps[i] = steps[j]
        slot_run[i] = j

    def harvest(i: int) -> None:
        j = slot_run[i]
        if j >= 0:
            rows = int(b.vs[i, K.S_NOUT])
            done.append((j, b.out[i, :rows].copy(), b.vs[i].copy()))
            slot_run[i] = -1

    queue = iter(range(len(runs)))
    step = 0
    for i, j in zip(range(n), queue):
        load(i, j, step)
    mujoco.mj_forward(model, data)
    pending = len(runs) - n
    compile_notice()
    _was_reset(data)
    while True:
        step = K.run(model._address, data._address, step, 2 ** 62, k_sample, dt, INPUT_DT_S, mj, b, pending > 0)
        if _was_reset(data):  # MuJoCo reset the whole model: the runs that were in it are re-run alone
            for i in range(n):
                if slot_run[i] >= 0:
                    lost.append(slot_run[i])
                    harvest(i)
                b.vs[i, K.S_STOPPED] = 1.0
        for i in range(n):
            if b.vs[i, K.S_STOPPED] > 0.0:
                harvest(i)
                if pending:
                    load(i, next(queue), step)
                    pending -= 1
        if all(j < 0 for j in slot_run):
            break
    results: list[SimResult | None] = [None] * len(runs)
    for j, rows, vs in done:
        code = int(vs[K.S_STOP_CODE])
        reason = K.STOP_REASONS[code] if code != K.STOP_END else ""
        status = "failed" if code == K.STOP_DIVERGED else ("stopped" if reason else "ok")
        stop_t = float(vs[K.S_STOP_T]) if code not in (K.STOP_NONE, K.STOP_END) else float("nan")
        results[j] = SimResult(runs[j], rows, reason, stop_t, status)
    return results, lost


def _invalid_inputs(run: Run) -> str:
    """Why a run cannot be simulated ("" if it can): its inputs must be finite over the whole maneuver."""
    t = np.arange(int(math.ceil(run.maneuver.duration_s / INPUT_DT_S)) + 2) * INPUT_DT_S
    for name, values in (("swa", run.maneuver.swa(t)), ("vx target", run.maneuver.vx(t))):
        bad = ~np.isfinite(values)
        if bad.any():
            return f"invalid input: non-finite {name} at t = {t[int(np.argmax(bad))]:.3f} s"
    return ""


def _failed(run: Run, reason: str) -> SimResult:
    import pandas as pd

    return SimResult(run, np.empty((0, K.NCH)), reason, 0.0, "failed",
                     _frame=pd.DataFrame(columns=[*CHANNELS, "stop_reason"]))


def simulate(runs: Sequence[Run] | Run, dt: float = PHYSICS_DT_S, *, slots: int | None = None,
             threads: int = 1) -> list[SimResult] | SimResult:
    """Simulate one run or many in one compiled model.

    ``slots``: vehicles advanced together (default: every run at once, whatever its vehicle); with fewer slots
    than runs, the runs of each vehicle go through their own model of ``slots`` copies of it, in which a slot
    whose run is over takes the next run at once (``_run_queue``), so it keeps ``slots`` vehicles running until
    the queue is empty. ``threads``: each such queue is dealt into this many queues (longest run first), each
    with a model of its own, advanced in as many threads at once (the compiled step loop releases the GIL; the
    models are built one at a time). Results are the same bytes whatever ``slots``, ``threads`` and the
    order of the runs. A run with non-finite inputs is not simulated (status 'failed', reason given); the runs
    that were in a model when MuJoCo itself had to reset it (any of its instability warnings) are re-run alone.
    """
    single = isinstance(runs, Run)
    batch = [runs] if single else list(runs)
    if not batch:
        return []
    if slots is not None and slots < 1:
        raise ValueError(f"slots must be >= 1, got {slots}")
    if not (isinstance(threads, int) and threads >= 1):
        raise ValueError(f"threads must be an integer >= 1, got {threads!r}")
    invalid = [_invalid_inputs(r) for r in batch]
    results: list[SimResult | None] = [_failed(r, why) if why else None for r, why in zip(batch, invalid)]
    valid = [k for k in range(len(batch)) if not invalid[k]]
    groups: dict[Vehicle | None, list[int]] = {}
    if slots is None or slots >= len(valid):  # everything at once: one model, whatever the vehicles
        groups[None] = valid
    else:  # a refilling batch takes runs of its own vehicle only
        for k in valid:
            groups.setdefault(batch[k].vehicle, []).append(k)
    queues = []
    for ks in groups.values():
        if not ks:
            continue
        if threads > 1 or (slots is not None and slots < len(ks)):  # longest first: the slots empty on short
            ks.sort(key=lambda k: -batch[k].maneuver.duration_s)   # runs at the end; threads share the work
        queues += [q for q in (ks[i::threads] for i in range(threads)) if q]

    def advance(ks: list[int]) -> tuple[list[int], list[SimResult | None], list[int]]:
        return (ks, *_run_queue([batch[k] for k in ks], dt, slots or len(ks)))

    if threads > 1 and len(queues) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(threads, len(queues)), thread_name_prefix="velheal-sim") as pool:
            done = list(pool.map(advance, queues))
    else:
        done = [advance(ks) for ks in queues]
    for ks, res, lost in done:
        for k, r in zip(ks, res):
            results[k] = r
        for j in lost:
            r = res[j]
            if len(ks) == 1:  # alone and still reset by MuJoCo: a failure of this run
                results[ks[j]] = SimResult(r.run, r.rows, "non_finite", r.stop_time_s, "failed", _frame=r.frame)
            else:
                results[ks[j]] = simulate(batch[ks[j]], dt)
    return results[0] if single else results


__all__ = ["PHYSICS_DT_S", "DriverSettings", "Road", "Run", "SimResult", "StopConditions", "road_specific_force",
           "simulate"]
