"""Running the MuJoCo vehicle: runs, roads, drivers, stop conditions, and 40 Hz logged-test output.

``simulate(runs)`` puts every run's vehicle into one compiled model (they do not interact) and advances them
together in the compiled loop of ``sim.kernel``; a run that hits a stop condition is frozen while the others
go on, and a batch that MuJoCo itself had to reset is re-run one vehicle at a time, so one diverging vehicle
never spoils the others. Results are DataFrames with the contract's logged-test columns plus sideslip, slip
angles and ratios, per-wheel F_z, F_x, F_y, mu, and the stop reason; on a tilted road (``Road.tilt``) also
``bank_rad`` and ``grade_rad``, and ``ax``, ``ay`` are then the accelerometer's specific force.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from velheal.models.logio import TILT_LIMIT_RAD
from velheal.models.sensors import SensorNoise, apply_sensor_noise
from velheal.models.vehicle import Vehicle

from . import kernel as K

_NOTICE = {"given": False}


def compile_notice(stream=None) -> bool:
    """Say once, on stderr, that the step loop is being compiled: true when numba has no cached build of it on
    disk (the first run after install, or after a change of the code); the build is then cached for every later
    process. Returns whether the notice was given now."""
    import os
    import sys

    if _NOTICE["given"] or K.run.signatures:
        return False
    try:
        cached = os.path.exists(K.run._cache._cache_file._index_path)
    except AttributeError:  # another numba's cache layout: say nothing rather than guess
        return False
    if cached:
        return False
    _NOTICE["given"] = True
    print("velheal: compiling the simulator's step loop (once after install; about a minute on 2 cores) ...",
          file=stream or sys.stderr, flush=True)
    return True
from .maneuvers import KPH, Maneuver
from .model import build, unloaded_radius_m

PHYSICS_DT_S = 0.0025  # 400 Hz: converged in flicks, on ice and at standstill (5 ms is not; see benchmarks)
INPUT_DT_S = 0.005  # inputs are tabulated at 200 Hz and interpolated linearly inside the loop
SAMPLE_DT_S = 0.025  # 40 Hz output, as the logged-test format


MAX_TILT_RAD = TILT_LIMIT_RAD  # |bank|, |grade|: the logged-test format's limit


@dataclass(frozen=True)
class Road:
    """Road friction per corner as a piecewise-constant schedule: rows (t_start_s, mu_fl, mu_fr, mu_rl, mu_rr);
    and the road's bank and grade relative to the car's heading: rows (t_s, bank_rad, grade_rad), linear between
    rows and held beyond them, empty for a level road.

    Bank phi > 0: the car's left side is up (an accelerometer at rest reads ay = g sin phi cos theta); grade
    theta > 0: uphill (ax = g sin theta at rest). ``sim.kernel._gravity_tilt`` applies them.
    """

    schedule: tuple[tuple[float, float, float, float, float], ...]
    tilt: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        if not self.schedule:
            raise ValueError("road schedule is empty")
        for row in self.schedule:
            if len(row) != 5 or not all(0.0 < m <= 2.0 for m in row[1:]):
                raise ValueError(f"road schedule row {row}: needs (t, 4 friction values in (0, 2])")
        times = [row[0] for row in self.tilt if len(row) == 3]
        for row in self.tilt:
            if len(row) != 3 or not all(math.isfinite(x) for x in row) or max(map(abs, row[1:])) > MAX_TILT_RAD:
                raise ValueError(f"road tilt row {row}: needs (t, bank_rad, grade_rad), finite, |angles| <= "
                                 f"{MAX_TILT_RAD} rad")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError("road tilt rows: times must be strictly increasing")

    def tilted(self, bank_rad: float = 0.0, grade_rad: float = 0.0) -> Road:
        """This road with a constant bank and grade."""
        return Road(self.schedule, ((0.0, float(bank_rad), float(grade_rad)),))

    @property
    def is_level(self) -> bool:
        return all(row[1] == 0.0 and row[2] == 0.0 for row in self.tilt)

    def bank_grade(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Bank and grade (rad) at times ``t``: two arrays of shape (n,)."""
        t = np.asarray(t, dtype=float)
        if not self.tilt:
            return np.zeros(t.shape), np.zeros(t.shape)
        rows = np.array(self.tilt, dtype=float)
        return np.interp(t, rows[:, 0], rows[:, 1]), np.interp(t, rows[:, 0], rows[:, 2])

    @classmethod
    def uniform(cls, mu: float) -> Road:
        return cls(((0.0, mu, mu, mu, mu),))

    @classmethod
    def split(cls, mu_left: float, mu_right: float) -> Road:
        return cls(((0.0, mu_left, mu_right, mu_left, mu_right),))

    @classmethod
    def change(cls, t_s: float, mu_before: float, mu_after: float) -> Road:
        return cls(((0.0,) + (mu_before,) * 4, (t_s,) + (mu_after,) * 4))

    def mu(self, t) -> np.ndarray:
        """Friction per corner at times ``t``: shape (n, 4)."""
        t = np.asarray(t, dtype=float)
        starts = np.array([r[0] for r in self.schedule])
        vals = np.array([r[1:] for r in self.schedule])
        i = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        return vals[i]

    @property
    def nominal_mu(self) -> float:
        return float(np.mean(self.schedule[0][1:]))


@dataclass(frozen=True)
class StopConditions:
    """Thresholds that end a run (thesis section 6.4.1); ``None`` disables one. Non-finite always stops."""

    vx_max_kph: float | None = 150.0
    vy_max_kph: float | None = 15.0
    yaw_rate_max_deg_s: float | None = 50.0
    wheel_lift: bool = True

    @classmethod
    def none(cls) -> StopConditions:
        return cls(None, None, None, False)


@dataclass(frozen=True)
class DriverSettings:
    """Speed PID (acceleration units: m/s^2 per m/s of error), steering actuator, traction control and ABS."""

    kp: float = 2.0
    ki: float = 1.0
    kd: float = 0.05
    traction_control: bool = True
    abs: bool = True
    slip_on: float = 0.7  # TC/ABS start to cut torque at this fraction of the peak slip 3 mu F_z / C_kappa
    slip_band: float = 0.5  # ... and have cut it to zero this fraction of the peak slip later
    steer_rate_limit_deg_s: float | None = None  # at the steering wheel


@dataclass(frozen=True)
class Run:
    """One simulation: a vehicle, a maneuver, a road, a driver and stop conditions."""

    vehicle: Vehicle
    maneuver: Maneuver
    road: Road = field(default_factory=lambda: Road.uniform(0.9))
    stops: StopConditions = field(default_factory=StopConditions.none)
    driver: DriverSettings = field(default_factory=DriverSettings)
    name: str = "run"
    sensor_noise: SensorNoise | None = None  # measured channels corrupted after the run (seeded); truth kept
    seed: int = 0


@dataclass
class SimResult:
    run: Run
    frame: pd.DataFrame
    stop_reason: str  # "" (ran to the end), or a stop condition's name, or "non_finite"
    stop_time_s: float
    status: str  # "ok" | "stopped" | "failed"

    @property
    def failed(self) -> bool:
        return self.status == "failed"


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


def road_specific_force(road: Road, t) -> tuple[np.ndarray, np.ndarray]:
    """What an accelerometer reads of gravity on the road's bank and grade, in the heading frame (m/s^2):
    (g sin theta, g sin phi cos theta), added to the kinematic ax = u' - v r, ay = v' + u r. Shapes (n,)."""
    bank, grade = road.bank_grade(t)
    return K.G * np.sin(grade), K.G * np.sin(bank) * np.cos(grade)


def _run_batch(runs: Sequence[Run], dt: float) -> tuple[list[SimResult], bool]:
    import mujoco

    vehicles = [r.vehicle for r in runs]
    model, data, lay = build(vehicles, dt)
    n = len(runs)
    duration = max(r.maneuver.duration_s for r in runs)
    k_sample = int(round(SAMPLE_DT_S / dt))
    if abs(k_sample * dt - SAMPLE_DT_S) > 1e-12:
        raise ValueError(f"physics step {dt} s does not divide the 25 ms sample period")
    n_steps = int(math.floor(duration / dt + 1e-9)) + 1
    n_out = (n_steps - 1) // k_sample + 1
    n_in = int(math.ceil(duration / INPUT_DT_S)) + 2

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
    # bodies of vehicle i: from its attachment body to the next one's
    roots = [int(model.body_rootid[b]) for b in lay.chassis_body]
    body_range = np.array([[roots[i], roots[i + 1] if i + 1 < n else model.nbody] for i in range(n)],
                          dtype=np.int64)
    vp = np.stack([_vehicle_params(r) for r in runs])
    vp[:, K.P_M_CHASSIS] = model.body_mass[lay.chassis_body]
    vp[:, K.P_M_CARRIER] = model.body_mass[lay.carrier_body[:, 0]]
    vp[:, K.P_M_WHEEL] = model.body_mass[lay.wheel_body[:, 0]]
    vs = np.zeros((n, K.NS))
    inp = np.stack([_inputs(r, n_in) for r in runs])
    out = np.full((n, n_out, K.NCH), np.nan)
    # initial state: rolling straight at the target's initial speed, wheels free-rolling, steering set
    for i, r in enumerate(runs):
        v0 = float(inp[i, 0, K.IN_VX])
        data.qvel[lay.free_dof[i]] = v0
        for c in range(4):
            data.qvel[lay.spin_dof[i, c]] = v0 / r.vehicle.wheel_radius_m
        delta0 = float(inp[i, 0, K.IN_SWA]) / r.vehicle.steering_ratio
        vs[i, K.S_DELTA] = vs[i, K.S_STEER] = delta0
        for c in range(2):
            data.qpos[lay.steer_qpos[i, c]] = delta0
    mujoco.mj_forward(model, data)
    freeze_qpos = data.qpos.copy()
    mj = K.MjArrays(data.xpos, data.xmat, data.xipos, data.cvel, data.subtree_com, data.qpos, data.qvel,
                    data.qacc, data.xfrc_applied, data.qfrc_applied)
    compile_notice()
    K.run(model._address, data._address, n_steps, k_sample, dt, INPUT_DT_S, mj,
          K.Batch(body_range, idx, vp, vs, inp, out, freeze_qpos))
    reset = any(int(data.warning[w].number) > 0 for w in (mujoco.mjtWarning.mjWARN_BADQACC,
                                                          mujoco.mjtWarning.mjWARN_BADQPOS,
                                                          mujoco.mjtWarning.mjWARN_BADQVEL,
                                                          mujoco.mjtWarning.mjWARN_BADCTRL))
    results = []
    for i, r in enumerate(runs):
        n_rows = int(vs[i, K.S_NOUT])
        frame = pd.DataFrame(out[i, :n_rows], columns=list(K.CHANNELS))
        if not r.road.is_level:  # the accelerometer reads specific force; the log carries the road's tilt
            gx, gy = road_specific_force(r.road, frame["t"])
            frame["ax"] += gx
            frame["ay"] += gy
            frame["bank_rad"], frame["grade_rad"] = r.road.bank_grade(frame["t"])
        code = int(vs[i, K.S_STOP_CODE])
        reason = K.STOP_REASONS[code] if code != K.STOP_END else ""
        status = "failed" if code == K.STOP_DIVERGED else ("stopped" if reason else "ok")
        stop_t = float(vs[i, K.S_STOP_T]) if code not in (K.STOP_NONE, K.STOP_END) else float("nan")
        if r.sensor_noise is not None and len(frame):
            frame = apply_sensor_noise(frame, r.sensor_noise, r.seed, wheel_radius_m=r.vehicle.wheel_radius_m)
        frame["stop_reason"] = reason
        results.append(SimResult(r, frame, reason, stop_t, status))
    return results, reset


def _invalid_inputs(run: Run) -> str:
    """Why a run cannot be simulated ("" if it can): its inputs must be finite over the whole maneuver."""
    t = np.arange(int(math.ceil(run.maneuver.duration_s / INPUT_DT_S)) + 2) * INPUT_DT_S
    for name, values in (("swa", run.maneuver.swa(t)), ("vx target", run.maneuver.vx(t))):
        bad = ~np.isfinite(values)
        if bad.any():
            return f"invalid input: non-finite {name} at t = {t[int(np.argmax(bad))]:.3f} s"
    return ""


def _failed(run: Run, reason: str) -> SimResult:
    frame = pd.DataFrame(columns=[*K.CHANNELS, "stop_reason"])
    return SimResult(run, frame, reason, 0.0, "failed")


def simulate(runs: Sequence[Run] | Run, dt: float = PHYSICS_DT_S) -> list[SimResult] | SimResult:
    """Simulate one run or a batch of runs in one model.

    A run with non-finite inputs is not simulated (status 'failed', reason given); a batch in which MuJoCo
    itself had to reset (any of its instability warnings) is re-run one vehicle at a time.
    """
    single = isinstance(runs, Run)
    batch = [runs] if single else list(runs)
    if not batch:
        return []
    invalid = [_invalid_inputs(r) for r in batch]
    if any(invalid):
        good = [r for r, why in zip(batch, invalid) if not why]
        done = iter(simulate(good, dt) if good else [])
        results = [_failed(r, why) if why else next(done) for r, why in zip(batch, invalid)]
        return results[0] if single else results
    results, reset = _run_batch(batch, dt)
    if reset:
        if len(batch) == 1:
            r = results[0]
            results = [SimResult(r.run, r.frame, "non_finite", r.stop_time_s, "failed")]
        else:
            results = [simulate(r, dt) for r in batch]
    return results[0] if single else results


__all__ = ["PHYSICS_DT_S", "DriverSettings", "Road", "Run", "SimResult", "StopConditions", "road_specific_force",
           "simulate"]
