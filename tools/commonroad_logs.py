"""Independent logged tests from the CommonRoad multi-body vehicle model (``data/logs``).

The thesis judged its estimators on tests that were never in the reference data. These logs mirror its test
types (longitudinal tests 1-3, lateral tests 1-6) on vehicles 1-3 of ``commonroad-vehicle-models`` (BSD
licence): a 29-state multi-body model with Pacejka magic-formula tyres that shares no code or tyre model with
our simulator.

    .venv/bin/python -m tools.commonroad_logs --out data/logs        # from the repository root

writes ``<name>.parquet`` (clean sensors) and ``<name>_noisy.parquet`` (``models.sensors`` noise, seeded),
each with its ``.vehicle.toml``. The package is an optional extra (``pip install .[logs]``) imported only
here.

How a run is made:

* road friction: the model has no friction parameter, so the magic formula's peak factors ``p_dx1``, ``p_dy1``
  and the lateral vertical shift ``p_vy3`` are scaled by mu (``p_vx1`` sits inside the sine in this
  implementation and scales with the peak already); ``p_hy1`` and ``p_vy1`` are zeroed (with the sign of the
  camber they make the model oscillate by itself in a straight line, about 1.3 Hz);
* driver: the steering-wheel angle profile / steering ratio is the road-wheel angle target, followed through
  the package's steering-rate input by feed-forward plus a P controller. The package clips that rate at 0.4
  rad/s; we raise the clip to ``STEER_RATE_LIMIT_RAD_S`` (1.2 rad/s road wheel, about 1100 deg/s at the
  steering wheel, a fast human) and refuse profiles that need more. Speed: feed-forward plus a PI controller
  on the acceleration input, with traction control and ABS that cut the command as the wheel slip nears the
  tyre's peak slip;
* integration: fixed-step RK4 at 1 kHz, inputs held over a step, a copy of the state passed to the model (it
  writes into it); an unrecorded 1 s run-in at the initial inputs lets suspension and wheel slip settle;
  samples every 25 ms;
* outputs: ``vx`` = state 3, ``vy`` = state 10 (sprung mass, body frame, at the sprung-mass CG: the model's
  reference point, within 3.5 cm of the whole-vehicle CG); accelerometer ``ax = u' - v r`` and
  ``ay = v' + u r`` from the model's derivatives at the sample; ``yaw_rate`` = state 5; ``swa`` = road-wheel
  angle (state 2) x steering ratio; ``omega_*`` = states 23-26 relabelled: the package's equations put its
  "left" wheels at y = -T/2 of its own y-left, yaw-counter-clockwise frame (they run faster, carry more load
  and give the yaw moment of the outer wheels in a left turn), so its LF, RF, LR, RR (states 23, 24, 25, 26)
  are our front-right, front-left, rear-right, rear-left: ``omega_fl`` = state 24, ``omega_fr`` = 23,
  ``omega_rl`` = 26, ``omega_rr`` = 25.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from velheal.models.logio import LOG_COLUMNS, write_log
from velheal.models.sensors import SensorNoise, apply_sensor_noise
from velheal.models.vehicle import Vehicle

SAMPLE_RATE_HZ = 40.0
STEP_S = 1e-3  # RK4 step
SAMPLE_EVERY = int(round(1.0 / (SAMPLE_RATE_HZ * STEP_S)))  # 25 steps per sample
STEERING_RATIO = 16.0  # not in the model: a typical passenger-car overall steering ratio (assumption)
STEER_RATE_LIMIT_RAD_S = 1.2  # road-wheel angle rate clip, raised from the package's 0.4 rad/s
STEER_GAIN_PER_S = 60.0  # P gain of the road-wheel angle controller
SPEED_KP_PER_S = 1.5  # PI speed controller on the acceleration input
SPEED_KI_PER_S2 = 0.4
SPEED_INTEGRAL_LIMIT_M = 2.0  # anti-windup: |integral of the speed error| (m)
# Traction control / ABS: the command is cut linearly between these fractions of the peak slip; the magic
# formula's peak slip scales with mu here (B = K / (C D) with D scaled by mu), about 0.12 at mu = 1.
PEAK_SLIP_AT_MU1 = 0.12
SLIP_CUT_START, SLIP_CUT_END = 0.5, 0.9
# Validity of the model (see simulate_with_diagnostics).
MIN_TYRE_LOAD_N = 0.0
SETTLE_S = 1.0  # unrecorded run-in at the initial inputs: suspension and wheel slip settle from init_mb
MAX_SLIP_ANGLE_DEG = 12.0
NOISE_SEED_BASE = 20240  # noisy variant seed = base + crc32(name) mod 10^6

# CommonRoad vehicle ids with a multi-body parameter set; names as in the parameter files' headers.
COMMONROAD_VEHICLES = {1: "Ford Escort", 2: "BMW 320i", 3: "VW Vanagon"}


class MissingExtraError(RuntimeError):
    """The optional ``commonroad-vehicle-models`` package is not installed."""


def _vehiclemodels():
    try:
        import vehiclemodels
        from vehiclemodels.init_mb import init_mb
        from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb
        from vehiclemodels.vehicle_parameters import setup_vehicle_parameters
    except ImportError as exc:
        raise MissingExtraError(
            "the log generator needs the optional package 'commonroad-vehicle-models' "
            "(module 'vehiclemodels'), "
            f"which is not importable ({exc}); install it with: pip install '.[logs]'") from None
    from importlib.metadata import PackageNotFoundError, version
    try:
        ver = version("commonroad-vehicle-models")
    except PackageNotFoundError:
        ver = getattr(vehiclemodels, "__version__", "unknown")
    return init_mb, vehicle_dynamics_mb, setup_vehicle_parameters, ver


# --- vehicle ------------------------------------------------------------------------------------------------
def commonroad_parameters(vehicle_id: int, mu: float, steer_rate_limit_rad_s: float = STEER_RATE_LIMIT_RAD_S):
    """The package's parameter object for ``vehicle_id`` (1-3) on a road of friction ``mu`` (module doc)."""
    if vehicle_id not in COMMONROAD_VEHICLES:
        raise ValueError(f"vehicle_id must be one of {sorted(COMMONROAD_VEHICLES)} (multi-body sets), "
                         f"got {vehicle_id!r}")
    if not (isinstance(mu, (int, float)) and 0.05 <= mu <= 1.5):
        raise ValueError(f"mu must lie in [0.05, 1.5], got {mu!r}")
    _, _, setup, _ = _vehiclemodels()
    p = copy.deepcopy(setup(vehicle_id=vehicle_id))
    p.tire.p_hy1 = 0.0
    p.tire.p_vy1 = 0.0
    p.tire.p_dx1 *= mu
    p.tire.p_dy1 *= mu
    p.tire.p_vy3 *= mu
    p.steering.v_max = float(steer_rate_limit_rad_s)
    p.steering.v_min = -float(steer_rate_limit_rad_s)
    return p


def drivetrain(p) -> str:
    return {1.0: "fwd", 0.0: "rwd"}.get(float(p.T_se), "awd")


def sidecar_vehicle(vehicle_id: int, p) -> Vehicle:
    """Our ``Vehicle`` for a CommonRoad parameter set: the eight sidecar numbers plus its drivetrain.

    ``yaw_inertia_kgm2`` is the package's ``I_z``: its yaw equation divides the moment of all tyre forces by
    it, with the total mass in the translational equations, so it acts as the whole vehicle's yaw inertia. a,
    b are measured from the sprung-mass CG (the model's reference point); track = mean of T_f and T_r.
    """
    return Vehicle.from_mapping({
        "name": f"CommonRoad {COMMONROAD_VEHICLES[vehicle_id]}",
        "mass_kg": round(float(p.m), 3),
        "yaw_inertia_kgm2": round(float(p.I_z), 3),
        "wheel_radius_m": float(p.R_w),
        "cg_to_front_m": round(float(p.a), 5),
        "cg_to_rear_m": round(float(p.b), 5),
        "track_m": round(0.5 * (float(p.T_f) + float(p.T_r)), 5),
        "steering_ratio": STEERING_RATIO,
        # [simulator]: the facts beyond the eight numbers that a user of the real car knows (its drivetrain, and
        # where the log's vx, vy, ax, ay, yaw rate are measured: the model's sprung-mass CG); CG height, unsprung
        # masses and brake split are left for our simulator to derive (it must cope with 8 numbers)
        "drivetrain": drivetrain(p),
        "reference_point": "sprung_cg",
    })


# --- profiles -----------------------------------------------------------------------------------------------
def smooth_step(t: np.ndarray, t0: float, dur: float) -> np.ndarray:
    """0 before t0, 1 after t0 + dur, a half cosine in between (peak slope pi / (2 dur))."""
    s = np.clip((t - t0) / dur, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def bump(t: np.ndarray, t0: float, dur: float) -> np.ndarray:
    """A sin^2 pulse from t0 to t0 + dur with peak 1 (peak slope pi / dur)."""
    s = np.clip((t - t0) / dur, 0.0, 1.0)
    return np.sin(np.pi * s) ** 2


def tapered_sine(t: np.ndarray, t0: float, dur: float, freq_hz: float, taper_s: float = 0.5) -> np.ndarray:
    """sin(2 pi f (t - t0)) between t0 and t0 + dur, faded in and out over ``taper_s``."""
    env = smooth_step(t, t0, taper_s) * (1.0 - smooth_step(t, t0 + dur - taper_s, taper_s))
    return env * np.sin(2.0 * np.pi * freq_hz * (t - t0))


Profile = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Maneuver:
    """One logged test: vehicle, road, driver inputs (swa in deg, speed in kph as functions of t in s)."""

    name: str
    vehicle_id: int
    mu: float
    duration_s: float
    maneuver: str
    thesis_test: str
    description: str
    swa_deg: Profile
    speed_kph: Profile
    stop_abs_beta_deg: float | None = None  # end the log at the onset of loss of control


def _const(v: float) -> Profile:
    return lambda t: np.full_like(t, v, dtype=float)


def _dlc(amp_deg: float, t0: float, dur: float, hold: float) -> Profile:
    """Double lane change: out (+, -), straight for ``hold``, back (-, +)."""
    t1 = t0 + 2 * dur + hold
    return lambda t: amp_deg * (bump(t, t0, dur) - bump(t, t0 + dur, dur) - bump(t, t1, dur)
                                + bump(t, t1 + dur, dur))


def maneuvers() -> list[Maneuver]:
    """The shipped tests, in the thesis's order."""
    out = [
        Maneuver(
            "lon1_wide_speed_range", 2, 1.0, 30.0, "wide speed range: accelerations and decelerations",
            "thesis longitudinal test 1 (5.2.1: D-class, dry, wide speed range, 800 points)",
            "BMW 320i on a dry road, 10 -> 120 -> 40 -> 80 -> 30 kph with a gentle 6 deg, 0.12 Hz "
            "steering weave",
            swa_deg=lambda t: 6.0 * np.sin(2 * np.pi * 0.12 * t),
            speed_kph=lambda t: (10.0 + 110.0 * smooth_step(t, 1.0, 12.0) - 80.0 * smooth_step(t, 15.0, 6.0)
                                 + 40.0 * smooth_step(t, 21.5, 4.0) - 50.0 * smooth_step(t, 26.0, 3.8)),
        ),
        Maneuver(
            "lon2_dlc_mu06", 3, 0.6, 15.0, "double lane change at constant speed",
            "thesis longitudinal test 2 (5.2.2: Cadillac Escalade, mu 0.6, constant-speed DLC, 505 points)",
            "VW Vanagon at 60 kph on mu 0.6, double lane change with 45 deg steering-wheel pulses",
            swa_deg=_dlc(45.0, 3.0, 1.3, 1.4),
            speed_kph=_const(60.0),
        ),
        Maneuver(
            "lon3_accel_brake_steer_mu06", 3, 0.6, 25.0, "acceleration and braking with steering",
            "thesis longitudinal test 3 (5.2.3: Cadillac Escalade, mu 0.6, steering from 12 to 17 s)",
            "VW Vanagon on mu 0.6: 30 -> 80 kph, braking to 35 kph while weaving 25 deg at 0.5 Hz (12-17 s), "
            "then 70 kph",
            swa_deg=lambda t: 25.0 * tapered_sine(t, 12.0, 5.0, 0.5),
            speed_kph=lambda t: (30.0 + 50.0 * smooth_step(t, 2.0, 8.0) - 45.0 * smooth_step(t, 12.0, 5.0)
                                 + 35.0 * smooth_step(t, 18.0, 5.0)),
        ),
        Maneuver(
            "lat1_dlc_85kph_dry", 3, 1.0, 12.0, "double lane change at 85 kph",
            "thesis lateral test 1 (6.2.1: Cadillac Escalade, dry, DLC at about 85 kph, 356 points)",
            "VW Vanagon at 85 kph on a dry road, double lane change with 30 deg steering-wheel pulses",
            swa_deg=_dlc(30.0, 2.5, 1.2, 1.1),
            speed_kph=_const(85.0),
        ),
        Maneuver(
            "lat2_step_steer_70kph", 2, 1.0, 20.0, "step steer at 70 kph",
            "thesis lateral test 2 (6.2.2: E-class, dry, step steer at 70 kph, 800 points)",
            "BMW 320i at 70 kph on a dry road: 35 deg steering-wheel step at 2 s (0.35 s), released at 13 s",
            swa_deg=lambda t: 35.0 * (smooth_step(t, 2.0, 0.35) - smooth_step(t, 13.0, 0.5)),
            speed_kph=_const(70.0),
        ),
        Maneuver(
            "lat3_low_speed_step_steer_wet", 1, 0.5, 15.0, "low-speed intense step steer",
            "thesis lateral test 3 (6.3.2: Chevrolet Equinox, measured, wet, low speed, intense step steer)",
            "Ford Escort at 25 kph on mu 0.5: 270 deg steering-wheel step at 2 s (0.5 s), released at 11 s",
            swa_deg=lambda t: 270.0 * (smooth_step(t, 2.0, 0.5) - smooth_step(t, 11.0, 0.8)),
            speed_kph=_const(25.0),
        ),
        Maneuver(
            "lat4_harsh_steer_ice_lt20kph", 1, 0.2, 20.0, "harsh steering below 20 kph on ice",
            "thesis lateral test 4 (6.3.3: Chevrolet Equinox, measured, icy road, < 20 kph, harsh steering)",
            "Ford Escort at 12-18 kph on mu 0.2: steering-wheel pulses of 240-340 deg and a 200 deg hold; "
            "the front tyres saturate",
            swa_deg=lambda t: (300.0 * bump(t, 1.5, 1.4) - 340.0 * bump(t, 3.2, 1.5)
                               + 240.0 * bump(t, 5.0, 1.2) - 300.0 * bump(t, 8.0, 1.2)
                               + 300.0 * bump(t, 9.2, 1.2)
                               + 200.0 * (smooth_step(t, 10.6, 0.6) - smooth_step(t, 14.0, 0.6))
                               - 280.0 * bump(t, 15.0, 1.6) + 250.0 * bump(t, 17.0, 1.4)),
            speed_kph=lambda t: 15.0 - 3.0 * smooth_step(t, 2.0, 3.0) + 6.0 * smooth_step(t, 7.0, 4.0)
            - 4.0 * smooth_step(t, 14.0, 4.0),
        ),
        Maneuver(
            "lat5_low_speed_harsh_steer_wet", 1, 0.5, 20.0, "low-speed harsh steering",
            "thesis lateral test 5 (6.4.2: Chevrolet Equinox, measured, wet, low speed, harsh steering)",
            "Ford Escort at 25-35 kph on mu 0.5: steering-wheel pulses of 160-220 deg and a 150 deg, 0.8 Hz "
            "slalom (12-16 s)",
            swa_deg=lambda t: (180.0 * bump(t, 2.0, 1.0) - 220.0 * bump(t, 3.0, 1.1)
                               + 160.0 * bump(t, 4.1, 0.9) - 200.0 * bump(t, 7.0, 1.0)
                               + 200.0 * bump(t, 8.0, 1.0)
                               + 150.0 * tapered_sine(t, 12.0, 4.0, 0.8, 0.4)),
            speed_kph=lambda t: 30.0 + 5.0 * smooth_step(t, 5.0, 2.0) - 10.0 * smooth_step(t, 9.5, 2.0),
        ),
        Maneuver(
            "lat6_flick_80kph", 2, 0.7, 14.0, "flick at 80 kph to the onset of loss of control",
            "thesis lateral test 6 (6.4.3: Cadillac Escalade, harsh flick at about 80 kph, vehicle not used "
            "in healing; only the part before loss of control is used)",
            "BMW 320i at 80 kph on mu 0.7: 60 deg steering-wheel pulse at 9 s, 140 deg counter-steer; the "
            "rear axle saturates and the car starts to spin; the log ends at the onset of loss of control, "
            "when a tyre leaves the model's validity (slip angle over 12 deg, twice the rear tyres' peak) or "
            "|sideslip| passes 20 deg. On mu 1.0 every CommonRoad vehicle lifts a wheel (not modelled) "
            "before it slides",
            swa_deg=lambda t: 60.0 * bump(t, 9.0, 0.8) - 140.0 * bump(t, 9.72, 0.9),
            speed_kph=_const(80.0),
            stop_abs_beta_deg=20.0,
        ),
    ]
    return out


# --- simulation ---------------------------------------------------------------------------------------------
class SimulationError(RuntimeError):
    pass


def _wheel_ground_speeds(x, p) -> tuple[float, float, float, float]:
    """Ground speed of each wheel centre along its heading, in the model's wheel order (states 23-26)."""
    d, u, r, v = x[2], x[3], x[5], x[10]
    cd, sd = math.cos(d), math.sin(d)
    return ((u + 0.5 * p.T_f * r) * cd + (v + p.a * r) * sd, (u - 0.5 * p.T_f * r) * cd + (v + p.a * r) * sd,
            u + 0.5 * p.T_r * r, u - 0.5 * p.T_r * r)


def tyre_loads_and_slip_angles(x, p) -> tuple[list[float], list[float]]:
    """Vertical load (N) and slip angle (rad) of each tyre in the model's order, as the model has them."""
    fz = [(x[16] + p.R_w * (math.cos(x[13]) - 1) - 0.5 * p.T_f * math.sin(x[13])) * p.K_zt,
          (x[16] + p.R_w * (math.cos(x[13]) - 1) + 0.5 * p.T_f * math.sin(x[13])) * p.K_zt,
          (x[21] + p.R_w * (math.cos(x[18]) - 1) - 0.5 * p.T_r * math.sin(x[18])) * p.K_zt,
          (x[21] + p.R_w * (math.cos(x[18]) - 1) + 0.5 * p.T_r * math.sin(x[18])) * p.K_zt]
    vf = x[10] + p.a * x[5] - x[14] * (p.R_w - x[16])
    vr = x[10] - p.b * x[5] - x[19] * (p.R_w - x[21])
    alpha = [math.atan(vf / (x[3] + 0.5 * p.T_f * x[5])) - x[2],
             math.atan(vf / (x[3] - 0.5 * p.T_f * x[5])) - x[2],
             math.atan(vr / (x[3] + 0.5 * p.T_r * x[5])), math.atan(vr / (x[3] - 0.5 * p.T_r * x[5]))]
    return fz, alpha


def slip_cut(slips: Sequence[float], peak_slip: float) -> float:
    """Command factor: 1 below SLIP_CUT_START x peak slip, 0 above SLIP_CUT_END x peak, linear between."""
    s = max(slips)
    lo, hi = SLIP_CUT_START * peak_slip, SLIP_CUT_END * peak_slip
    return min(1.0, max(0.0, (hi - s) / (hi - lo)))


def simulate(m: Maneuver) -> pd.DataFrame:
    """Run one maneuver; the clean 40 Hz log (contract columns + ``beta``, ``mu``)."""
    return simulate_with_diagnostics(m)[0]


def simulate_with_diagnostics(m: Maneuver) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Run one maneuver: the clean 40 Hz log and the run's validity figures and stop reason.

    The model has no wheel lift-off and its combined-slip formula reverses the longitudinal force beyond about
    13 deg of slip angle, so a sample with a tyre load <= MIN_TYRE_LOAD_N or a slip angle above
    MAX_SLIP_ANGLE_DEG is outside its validity: a maneuver with ``stop_abs_beta_deg`` ends there (loss of
    control), any other raises SimulationError.
    """
    init_mb, dynamics, _, _ = _vehiclemodels()
    p = commonroad_parameters(m.vehicle_id, m.mu)
    n_samples = int(round(m.duration_s * SAMPLE_RATE_HZ))
    n_settle = int(round(SETTLE_S / STEP_S))
    n_steps = n_settle + n_samples * SAMPLE_EVERY  # the last sample is at n_steps - SAMPLE_EVERY
    tk = np.maximum((np.arange(n_steps + 1) - n_settle) * STEP_S, 0.0)  # profiles hold their t = 0 values
    delta_ref = np.radians(m.swa_deg(tk)) / STEERING_RATIO
    ddelta_ref = np.gradient(delta_ref, STEP_S)
    need = float(np.max(np.abs(ddelta_ref)))
    if need > STEER_RATE_LIMIT_RAD_S:
        i = int(np.argmax(np.abs(ddelta_ref)))
        raise ValueError(f"{m.name}: the steering profile needs a road-wheel rate of {need:.3f} rad/s at "
                         f"t = {tk[i]:.3f} s, above the {STEER_RATE_LIMIT_RAD_S} rad/s clip")
    v_ref = m.speed_kph(tk) / 3.6
    dv_ref = np.gradient(v_ref, STEP_S)
    if v_ref.min() < 1.0:
        raise ValueError(f"{m.name}: speed target below 1 m/s (the model turns kinematic below 0.1 m/s)")

    x = np.array(init_mb([0.0, 0.0, float(delta_ref[0]), float(v_ref[0]), 0.0, 0.0, 0.0], p), dtype=float)
    f = lambda xs, u: np.array(dynamics(xs.tolist(), u, p), dtype=float)
    front_driven, rear_driven = float(p.T_se) > 0.0, float(p.T_se) < 1.0
    peak_slip = PEAK_SLIP_AT_MU1 * m.mu
    integ = 0.0
    rows: list[list[float]] = []
    stop_beta = math.radians(m.stop_abs_beta_deg) if m.stop_abs_beta_deg else None
    alpha_lim = math.radians(MAX_SLIP_ANGLE_DEG)
    diag: dict[str, Any] = {"stop_reason": "end of maneuver", "min_tyre_load_n": float("inf"),
                            "max_abs_slip_angle_deg": 0.0}
    for k in range(n_steps):
        # driver: steering (feed-forward + P), speed (feed-forward + PI) with traction control / ABS
        u_steer = float(ddelta_ref[k] + STEER_GAIN_PER_S * (delta_ref[k] - x[2]))
        err = float(v_ref[k] - x[3])
        a_cmd = float(dv_ref[k] + SPEED_KP_PER_S * err + SPEED_KI_PER_S2 * integ)
        uw = _wheel_ground_speeds(x, p)
        slip = [(p.R_w * x[23 + i] - uw[i]) / max(abs(uw[i]), 0.5) for i in range(4)]
        if a_cmd > 0.0:
            driven = [s for s, d in zip(slip, (front_driven, front_driven, rear_driven, rear_driven)) if d]
            cut = slip_cut(driven, peak_slip)
        else:
            cut = slip_cut([-s for s in slip], peak_slip)
        a_cmd *= cut
        if cut >= 1.0 or (err > 0) != (a_cmd > 0):  # anti-windup: integrate only when not cut
            integ = min(SPEED_INTEGRAL_LIMIT_M, max(-SPEED_INTEGRAL_LIMIT_M, integ + err * STEP_S))
        u = [u_steer, a_cmd]
        try:
            k1 = f(x, u)
            if k >= n_settle and (k - n_settle) % SAMPLE_EVERY == 0:
                t_s = (k - n_settle) * STEP_S
                r, vx, vy = x[5], x[3], x[10]
                beta = math.atan2(vy, vx)
                fz, alpha = tyre_loads_and_slip_angles(x, p)
                invalid = None
                if min(fz) <= MIN_TYRE_LOAD_N:
                    invalid = f"tyre load {min(fz):.0f} N (wheel lift: outside the model)"
                elif max(abs(a) for a in alpha) > alpha_lim:
                    invalid = (f"slip angle {math.degrees(max(abs(a) for a in alpha)):.1f} deg > "
                               f"{MAX_SLIP_ANGLE_DEG} deg (outside the model's combined-slip formula)")
                if invalid and stop_beta is None:
                    raise SimulationError(f"{m.name}: at t = {t_s:.3f} s {invalid}; soften the maneuver")
                if invalid or (stop_beta is not None and abs(beta) > stop_beta):
                    diag["stop_reason"] = (f"t = {t_s:.3f} s: " +
                                           (invalid or f"|sideslip| {math.degrees(abs(beta)):.1f} deg > "
                                                       f"{m.stop_abs_beta_deg} deg"))
                    break
                diag["min_tyre_load_n"] = min(diag["min_tyre_load_n"], float(min(fz)))
                diag["max_abs_slip_angle_deg"] = max(diag["max_abs_slip_angle_deg"],
                                                     math.degrees(max(abs(a) for a in alpha)))
                # contract order FL, FR, RL, RR (y left) = model states 24, 23, 26, 25 (see module doc)
                rows.append([t_s, x[2] * STEERING_RATIO, x[24], x[23], x[26], x[25],
                             k1[3] - r * vy, k1[10] + r * vx, r, vx, vy, beta, m.mu])
            k2 = f(x + 0.5 * STEP_S * k1, u)
            k3 = f(x + 0.5 * STEP_S * k2, u)
            k4 = f(x + STEP_S * k3, u)
        except (ZeroDivisionError, ValueError, OverflowError) as exc:
            raise SimulationError(f"{m.name}: the CommonRoad model failed at "
                                  f"t = {(k - n_settle) * STEP_S:.3f} s: "
                                  f"{type(exc).__name__}: {exc}") from None
        x = x + (STEP_S / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        x[23:27] = np.maximum(x[23:27], 0.0)  # the model forbids negative wheel spin
        if not np.isfinite(x).all():
            raise SimulationError(f"{m.name}: non-finite state at t = {(k + 1 - n_settle) * STEP_S:.3f} s")
    frame = pd.DataFrame(rows, columns=[*LOG_COLUMNS, "beta", "mu"])
    return frame, diag


# --- writing ------------------------------------------------------------------------------------------------
def noise_seed(name: str) -> int:
    """The noisy variant's seed: fixed per log name."""
    return NOISE_SEED_BASE + zlib.crc32(name.encode("utf-8")) % 1_000_000


def _round_frame(frame: pd.DataFrame) -> pd.DataFrame:
    """Round to 1e-9 (far below any sensor resolution) so that the bytes do not depend on the last ulp."""
    out = frame.copy()
    for c in out.columns:
        out[c] = np.round(out[c].to_numpy(dtype=float), 9)
    return out


def write_maneuver(m: Maneuver, out_dir: Path, noise: SensorNoise) -> tuple[Path, Path, pd.DataFrame]:
    """Simulate ``m``, write its clean and noisy logs with sidecars; return both paths and the clean frame."""
    _, _, _, ver = _vehiclemodels()
    p = commonroad_parameters(m.vehicle_id, m.mu)
    vehicle = sidecar_vehicle(m.vehicle_id, p)
    clean, diag = simulate_with_diagnostics(m)
    clean = _round_frame(clean)
    seed = noise_seed(m.name)
    noisy = _round_frame(apply_sensor_noise(clean, noise, seed, wheel_radius_m=vehicle.wheel_radius_m))
    source = {
        "generator": "tools.commonroad_logs",
        "model": f"commonroad-vehicle-models {ver}, multi-body model (vehicle_dynamics_mb), BSD licence",
        "commonroad_vehicle_id": m.vehicle_id,
        "integration": "fixed-step RK4 at 1 kHz, sampled at 40 Hz",
        "tire_friction_scaling": "p_dx1, p_dy1, p_vy3 x mu; p_hy1 = p_vy1 = 0",
        "steer_rate_limit_rad_s": STEER_RATE_LIMIT_RAD_S,
        "reference_point": "sprung-mass CG (vx state 3, vy state 10)",
        "min_tyre_load_n": round(diag["min_tyre_load_n"], 1),
        "max_abs_slip_angle_deg": round(diag["max_abs_slip_angle_deg"], 2),
    }
    note = (f"{m.description}. Steering ratio {STEERING_RATIO:g} assumed (not in the CommonRoad model); "
            f"yaw inertia = CommonRoad I_z (acts as the whole vehicle's); a, b from the sprung-mass CG; "
            f"track = mean of front and rear.")
    paths = []
    for frame, variant in ((clean, "clean"), (noisy, "noisy")):
        test = {"maneuver": m.maneuver, "mu": m.mu,
                "vehicle_model": f"CommonRoad multi-body model, vehicle {m.vehicle_id} "
                                 f"({COMMONROAD_VEHICLES[m.vehicle_id]})",
                "thesis_test": m.thesis_test,
                "sensors": "ideal (model states)" if variant == "clean" else
                           f"automotive-grade noise (see [sensor_noise]), seed {seed}",
                "stop_reason": diag["stop_reason"], "note": note}
        extra = {"source": dict(source)}
        if variant == "noisy":
            extra["sensor_noise"] = {"seed": seed, **noise.as_dict()}
        stem = m.name if variant == "clean" else f"{m.name}_noisy"
        paths.append(write_log(out_dir / f"{stem}.parquet", frame, vehicle, test=test, extra=extra))
    return paths[0], paths[1], clean


def summary(frame: pd.DataFrame) -> dict[str, float]:
    return {"duration_s": float(frame["t"].iloc[-1] - frame["t"].iloc[0] + 1 / SAMPLE_RATE_HZ),
            "vx_min_kph": float(frame["vx"].min() * 3.6), "vx_max_kph": float(frame["vx"].max() * 3.6),
            "max_abs_vy_mps": float(frame["vy"].abs().max()),
            "max_abs_ay_mps2": float(frame["ay"].abs().max()),
            "max_abs_beta_deg": float(np.degrees(frame["beta"].abs().max()))}


def generate(out_dir: str | Path, names: Sequence[str] | None = None, noise: SensorNoise | None = None,
             progress: Callable[[str], None] | None = None) -> list[Path]:
    """Write the selected (default: all) logs into ``out_dir``; returns the written Parquet paths."""
    _vehiclemodels()  # fail early and clearly when the extra is missing
    catalogue = {m.name: m for m in maneuvers()}
    if names:
        unknown = [n for n in names if n not in catalogue]
        if unknown:
            raise ValueError(f"unknown log name(s) {', '.join(unknown)}; known: {', '.join(catalogue)}")
        selected = [catalogue[n] for n in names]
    else:
        selected = list(catalogue.values())
    out_dir = Path(out_dir)
    noise = noise or SensorNoise()
    written: list[Path] = []
    for i, m in enumerate(selected, 1):
        t0 = time.perf_counter()
        clean_path, noisy_path, clean = write_maneuver(m, out_dir, noise)
        written += [clean_path, noisy_path]
        if progress:
            s = summary(clean)
            progress(f"[{i}/{len(selected)}] {m.name}: {s['duration_s']:.2f} s, {s['vx_min_kph']:.0f}-"
                     f"{s['vx_max_kph']:.0f} kph, max|vy| {s['max_abs_vy_mps']:.2f} m/s, max|ay| "
                     f"{s['max_abs_ay_mps2']:.2f} m/s^2, max|beta| {s['max_abs_beta_deg']:.1f} deg "
                     f"({time.perf_counter() - t0:.1f} s)")
    return written


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tools.commonroad_logs",
        description="Generate the independent logged tests (clean and noisy) with the CommonRoad multi-body "
                    "model.")
    parser.add_argument("--out", required=True, help="output folder (e.g. data/logs)")
    parser.add_argument("--only", action="append", metavar="NAME", help="generate only this log (repeatable)")
    parser.add_argument("--list", action="store_true", help="list the logs and exit")
    args = parser.parse_args(argv)
    if args.list:
        for m in maneuvers():
            print(f"{m.name}: {m.description} [{m.thesis_test}]")
        return 0
    try:
        generate(args.out, args.only, progress=lambda s: print(s, flush=True))
    except MissingExtraError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SimulationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
