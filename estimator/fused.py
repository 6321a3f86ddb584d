"""The fused estimator (``--method fused``): vx and vy from the IMU's kinematics, corrected by the wheel speeds, the
linear bicycle model where it holds and a kernel estimate of vy weighted by its confidence.

State x = [vx, vy, b_ax, b_ay, b_r, k_c] (m/s, m/s, m/s^2, m/s^2, rad/s, 1). Prediction, the kinematics at the CG
driven by the measured accelerometer and gyro (exact for a rigid body on a level road; a constant bank or grade
and the sensors' constant offsets are taken up by the bias states):

    r = r_m - b_r,   vx' = (a_x,m - b_ax) + r vy,   vy' = (a_y,m - b_ay) - r vx        (explicit Euler per step)

and k_c, the common factor on both axles' cornering stiffness (a random walk, ``q_stiffness_rts``, from 1 with
``p0_stiffness``): a real car's tires are not the sidecar's, and a filter that takes the model's stiffness as
exact pulls vy to the model's steady state (on a step steer by 2x the error of the kernel it is given).

Scalar corrections, each a pseudo-measurement with its own variance (extended Kalman filter, sequential updates):

* wheels: each wheel's rolling speed moved to the CG, vx_i = (R_e w_i - sin(delta)(vy + a r)) / cos(delta) + r y_i
  (front) and R_e w_i + r y_i (rear); braking (a_x,m < -band): the largest (the wheel that slips least), driving
  (> +band): the smallest, otherwise their mean. Rejected while it slips: its acceleration disagrees with a_x,m by
  more than ``wheel_accel_margin_mps2`` or its innovation leaves the ``gate_sigmas`` gate. Its variance grows with
  the longitudinal slip a driven or braked wheel needs, proportional to |a_x| vx.
* bicycle (u >= ``u_min_mps``), by ``bicycle_form``: "both", the lateral acceleration the linear tires give,
  a_y = k_c [C_f (delta - (vy + a r)/vx) + C_r (b r - vy)/vx] / m (eq. 4.3-4.4), against the measured a_y;
  "rear", the rear axle's force from the measured motion, F_yr = (a m a_y - I_z r') / L (eq. 4.2, r' differenced
  from the gyro), against k_c C_r (b r - vy)/vx, both as the acceleration of the axle's mass share: no steering
  angle and no front tire, which leave their linear range first on a car that understeers; "axles", each axle
  so, gated on its own; "auto" (default), "rear" when K_us = m/L (b/C_f - a/C_r) > 0 with the filter's
  stiffnesses, else "both". The standard deviation grows with |a_y| (the tires leave their linear range), gated
  like the wheels; below ``u_min_mps`` vy = b r (zero rear slip). A gate that has refused ``gate_reset_steps`` corrections in a row lets
  the next one through with the velocities' variance raised (for the bicycle only below
  ``gate_reset_ay_mps2``, where the linear tires hold on any road): a wrong state cannot lock out its own cure.
* kernel: the NW or GPR vy on the reference store, fed the filter's own vx (as its speed u) and previous vy
  (``kernel_feed_filter``; else its own recursion). Its standard deviation (:meth:`FusedStream.kernel_sigma`):
  ``kernel_floor_mps`` (the simulator-to-car mismatch the neighbours cannot see) plus, for GPR, its own
  predictive one x ``kernel_gpr_gain``; for NW ``kernel_count_mps / sqrt(n_ellipsoid)``, the vy spread of its
  nearest store rows and a power of their mean distance (a confidence model fitted on the kernel's errors on
  simulator logs: off the store it is wrong by metres per second); times ``kernel_extrapolation_factor`` outside
  the store's bounds.

The 95 % interval of vx is +-1.96 ``interval_scale`` sigma from the state covariance. That of vy comes from a
variance model of the fused vy error fitted on simulator data (:func:`calibrate_vy_interval`):

    s^2 = (``interval_covariance`` sigma_vy)^2 + (``interval_disagreement`` d)^2 + ``interval_floor_mps``^2
          + (``interval_relative`` vy)^2,      half-width = ``interval_z`` s

with d the RMS of kernel vy - filter vy over ``interval_tau_s``, and weights of its own for each bicycle form
(``both_interval_*`` for the both-axle correction, :meth:`FusedNoise.for_form`): the covariance of a filter that takes
time-correlated pseudo-measurement errors as white says little about its error (on the fit logs the most logs
are covered within 90-97 % with its weight at the smallest tried, 0.05; the variance a coasting filter
adds over missing samples enters at full weight), the disagreement and the size of vy (the model mismatch of tires and
store scales with the sideslip) say more.

Two models side by side (multiple-model adaptive estimation): the filter above, and the same filter for a car
that the linear bicycle model does not describe (its bicycle and axle standard deviations x ``alt_bicycle_factor``,
the kernel trusted by its own confidence: NW without the distance term, GPR with ``alt_kernel_gpr_gain``; its
accelerometer offsets held at 0 unless ``alt_accel_bias``: with no linear model that holds, they are not separable
from the kernel's slow errors, and learning them cost the real car's development window 0.525 -> 0.567). Both
take every correction; the estimate is their mixture, weighted by the likelihood of each one's bicycle
innovations, log N(innovation; 0, S) with the squared normalised innovation capped at ``gate_sigmas``^2, counted
only where |a_y| < ``model_check_ay_mps2`` (where the linear tires claim to hold, so that a tire at its limit is no
evidence) and forgotten over ``model_check_tau_s`` of such samples (0: the first filter alone); before any
evidence the two weigh the same (measured both ways: a prior for the first model helps a simulator log cut
mid-turn, 0.033 -> 0.030 m/s, and costs the real car's first second, 0.237 -> 0.296). On the simulator fit set the
second model's weight stays near 0.01; on a real car whose linear model's innovations are ten times its stated
noise it takes over.

A sample with a missing or non-finite channel is flagged ``valid=False``: the filter predicts through it with the
last good IMU sample and recovers. The noise settings (:class:`FusedNoise` defaults) were fitted once on
simulator data, never on a log being estimated (``tools/fit_fused_noise.py``,
``benchmarks/results/fused_noise_fit.md``); the second model's (``model_check_*``, ``alt_*``), on which the
simulator fit set is neutral, were set a priori and checked on the real run's development window (its 100-200 s,
healed from its 0-100 s), never on the seconds it is scored on (README).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import NamedTuple

import numba
import numpy as np
import pandas as pd
from velheal.jitcache import load_without_refresh

from .arbiter import StoreArbiter
from .core import SAMPLE_COLUMNS, KernelEstimator, stream_rows
from .features import DT_S, VehicleConstants
from .gpr import Z95
from .selection import MODE_NEIGHBOURS, _tree_query
from .store import ReferenceStore

KERNELS = ("nw", "gpr")
# the kernel inside the filter unless one is named: GPR, whose variance says where it is unsure (chosen on the
# development logs, where fused-NW once exceeds the best single method by 2.37x and fused-GPR never, and on the
# real Stanford development split, 0.390 m/s against 0.525 with the base store; README, "Fused estimator")
DEFAULT_KERNEL = "gpr"
FUSED_COLUMNS = ("vx_est", "vx_lower", "vx_upper", "vy_est", "vy_lower", "vy_upper", "kernel_vy", "model_weight")
AX_BAND_MPS2 = 0.5  # |a_x| below this counts as free rolling
BICYCLE_FORMS = ("auto", "both", "rear", "axles")
BOTH_INTERVAL = ("interval_covariance", "interval_disagreement", "interval_floor_mps", "interval_relative",
                 "interval_z")
STIFFNESS_RANGE = (0.3, 3.0)  # the cornering-stiffness factor k_c is kept inside this


@dataclass(frozen=True)
class FusedNoise:
    """Noise settings of the fused filter (standard deviations, SI units; ``q_*`` per sample step or per
    sqrt(s) as named). Defaults fitted on simulator data (``tools/fit_fused_noise.py``), the second model's
    checked on a real run's development window (module docstring)."""

    q_v_mps: float = 0.003  # velocity random walk per step (accelerometer noise, unmodelled roll and pitch)
    q_bias_a_mps2_rts: float = 0.003  # accelerometer-bias random walk per sqrt(s)
    q_bias_r_radps_rts: float = 0.0005  # gyro-bias random walk per sqrt(s)
    p0_v_mps: float = 0.5
    p0_bias_a_mps2: float = 0.3
    p0_bias_r_radps: float = 0.01
    p0_stiffness: float = 0.3  # prior sd of the common cornering-stiffness factor k_c (0: the model's C fixed)
    q_stiffness_rts: float = 0.01  # its random walk per sqrt(s)
    stiffness_ay_min_mps2: float = 1.0  # k_c learned only for |a_y| in this band: below it the linear model's a_y
    stiffness_ay_max_mps2: float = 6.0  # is sensor noise (a regression on it pulls k_c to 0), above it the tires
    # leave their linear range (k_c would take up the saturation)
    wheel_mps: float = 0.05  # a free-rolling wheel's speed noise at the CG
    wheel_slip_per_mps2: float = 0.02  # + this x |a_x| x vx: slip of a driven or braked wheel
    wheel_accel_margin_mps2: float = 6.0  # |wheel acceleration - a_x| beyond this: the wheel slips
    gate_sigmas: float = 4.0  # innovation gate of the wheel and bicycle corrections
    gate_reset_steps: int = 20  # after this many refusals in a row the next correction is taken ungated
    gate_reset_ay_mps2: float = 1.0  # the bicycle's reset only below this |a_y| (where the linear tires hold)
    bicycle_ay_mps2: float = 0.015  # linear-tire a_y error at small a_y
    bicycle_ay_growth: float = 0.2  # + this x |a_y| (share of the measured a_y the linear tires get wrong)
    bicycle_form: str = "auto"  # "both": a_y of both axles' linear tires; "rear": the rear axle's force (from a_y
    # and the yaw acceleration) against its linear tire; "axles": front and rear so, each gated on its own;
    # "auto": "rear" for a car that understeers (K_us > 0 with the filter's stiffnesses: its front axle saturates
    # first, the rear's linear relation holds longest and needs no steering angle), "both" otherwise
    axle_ay_mps2: float = 0.8  # "rear" and "axles": the axle relation's error at small a_y (sensor noise included)
    axle_ay_growth: float = 0.4  # + this x the axle's |a_y|
    yaw_accel_radps2: float = 0.1  # noise of the yaw acceleration differenced from the gyro ("rear", "axles")
    u_min_mps: float = 3.0  # below it the bicycle model is replaced by vy = b r
    kinematic_vy_mps: float = 0.1  # error of vy = b r at low speed
    kernel_floor_mps: float = 0.06
    kernel_count_mps: float = 0.0  # NW: + this / sqrt(n_ellipsoid)
    kernel_spread_gain: float = 3.0  # NW: + this x the vy spread (std) of its kernel_neighbours nearest store rows
    kernel_distance_mps: float = 0.0736  # NW: + this x (their mean distance in ellipsoid radii) ** the power
    kernel_distance_power: float = 2.0
    kernel_neighbours: int = 20
    kernel_confidence_every: int = 4  # NW: the neighbours' spread and distance found every this many steps (cost)
    kernel_gpr_gain: float = 16.0  # GPR: + this x its own predictive standard deviation
    kernel_extrapolation_factor: float = 1.0
    kernel_disagreement_gain: float = 0.0  # + this x the running RMS kernel - filter vy (a kernel that keeps
    # disagreeing with the physics is trusted less); 8 fits the simulator set best but costs the real car (README)
    kernel_feed_filter: bool = False  # the kernel's previous-vy feature: the filter's vy (else its own recursion)
    model_check_tau_s: float = 5.0  # the second model (module docstring): evidence forgotten over this (0: off)
    model_check_ay_mps2: float = 3.0  # bicycle innovations are evidence only below this |a_y|
    alt_bicycle_factor: float = 3.0  # the second model's bicycle and axle standard deviations x this
    alt_kernel_gpr_gain: float = 1.0  # the second model's GPR gain (its NW has no distance term)
    alt_accel_bias: bool = False  # the second model learns accelerometer offsets (default: held at 0; without a
    # linear model that holds they are not separable from the kernel's slow errors)
    interval_scale: float = 1.0  # vx: 95 % half-width = 1.96 x this x its sigma (the gain is unchanged)
    # vy: 95 % half-width = interval_z sqrt((interval_covariance sigma_vy)^2 + (interval_disagreement d)^2
    #     + interval_floor_mps^2 + (interval_relative vy)^2), d the RMS of kernel vy - filter vy over interval_tau_s
    interval_covariance: float = 0.05
    interval_disagreement: float = 0.468
    interval_floor_mps: float = 0.0
    interval_relative: float = 0.268
    interval_z: float = 2.05
    interval_tau_s: float = 1.0
    # the same model of a filter with the both-axle bicycle correction (bicycle_form "both", or "auto" on a car
    # that does not understeer), whose errors differ: its own weights
    both_interval_covariance: float = 0.25
    both_interval_disagreement: float = 0.672
    both_interval_floor_mps: float = 0.0
    both_interval_relative: float = 0.227
    both_interval_z: float = 2.12

    def __post_init__(self) -> None:
        for name in ("gate_reset_steps", "kernel_neighbours", "kernel_confidence_every"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"FusedNoise: {name} must be an integer >= 1, got {v!r}")
        if not isinstance(self.alt_accel_bias, bool):
            raise ValueError(f"FusedNoise: alt_accel_bias must be true or false, got {self.alt_accel_bias!r}")
        if not isinstance(self.kernel_feed_filter, bool):
            raise ValueError(f"FusedNoise: kernel_feed_filter must be true or false, got {self.kernel_feed_filter!r}")
        if self.bicycle_form not in BICYCLE_FORMS:
            raise ValueError(f"FusedNoise: bicycle_form must be one of {', '.join(BICYCLE_FORMS)}, "
                             f"got {self.bicycle_form!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "bicycle_form":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"FusedNoise: {f.name} must be a finite number >= 0, got {v!r}")
        for name in ("q_v_mps", "p0_v_mps", "p0_bias_a_mps2", "p0_bias_r_radps", "wheel_mps", "gate_sigmas",
                     "bicycle_ay_mps2", "u_min_mps", "kinematic_vy_mps", "kernel_floor_mps", "interval_scale",
                     "interval_z", "interval_tau_s", "both_interval_z", "alt_bicycle_factor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FusedNoise: {name} must be positive")

    def for_form(self, form: str) -> FusedNoise:
        """These settings with the vy interval model of a filter whose bicycle correction has ``form``."""
        if form != "both":
            return self
        return replace(self, **{k: getattr(self, f"both_{k}") for k in BOTH_INTERVAL})

    def alternative(self) -> FusedNoise:
        """The second model's settings: the linear bicycle model not this car's, the kernel trusted by its own
        confidence."""
        k = self.alt_bicycle_factor
        return replace(self, bicycle_ay_mps2=k * self.bicycle_ay_mps2, bicycle_ay_growth=k * self.bicycle_ay_growth,
                       axle_ay_mps2=k * self.axle_ay_mps2, axle_ay_growth=k * self.axle_ay_growth,
                       kernel_distance_mps=0.0, kernel_gpr_gain=self.alt_kernel_gpr_gain, model_check_tau_s=0.0,
                       **({} if self.alt_accel_bias else {"q_bias_a_mps2_rts": 0.0, "p0_bias_a_mps2": 1e-4}))

    def describe(self) -> str:
        return ", ".join(f"{k}={str(v).lower() if isinstance(v, bool) else v if isinstance(v, str) else format(v, 'g')}"
                         for k, v in asdict(self).items())


class FusedResult(NamedTuple):
    """One fused step: both targets with their 95 % intervals, the kernel's own vy and its neighbourhood, and the
    second model's weight (1: this car's bicycle innovations say its linear model does not describe it, and the
    estimate rests on the kernel and the IMU)."""

    t: float
    vx: float
    vx_lower: float
    vx_upper: float
    vy: float
    vy_lower: float
    vy_upper: float
    kernel_vy: float
    n_ellipsoid: int
    n_used: int
    valid: bool
    extrapolating: bool
    model_weight: float = math.nan


@numba.njit(cache=True)
def _predict(x, P, q, ax_m, ay_m, r_m, dt):
    vx, vy, bax, bay, br = x[0], x[1], x[2], x[3], x[4]
    r = r_m - br
    x[0] = vx + dt * (ax_m - bax + r * vy)
    x[1] = vy + dt * (ay_m - bay - r * vx)
    n = x.shape[0]
    F = np.eye(n)
    F[0, 1], F[0, 2], F[0, 4] = dt * r, -dt, -dt * vy
    F[1, 0], F[1, 3], F[1, 4] = -dt * r, -dt, dt * vx
    T = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += F[i, k] * P[k, j]
            T[i, j] = acc
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += T[i, k] * F[j, k]
            P[i, j] = acc
    for i in range(n):
        P[i, i] += q[i] * (dt / DT_S)


@numba.njit(cache=True)
def _update(x, P, h, innovation, variance, gate):
    """Scalar EKF update in place; False (nothing changed) when |innovation| > gate sigmas (gate <= 0: none)."""
    n = x.shape[0]
    Ph = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for k in range(n):
            acc += P[i, k] * h[k]
        Ph[i] = acc
    s = variance
    for i in range(n):
        s += h[i] * Ph[i]
    if gate > 0.0 and innovation * innovation > gate * gate * s:
        return False
    for i in range(n):
        x[i] += Ph[i] / s * innovation
    for i in range(n):
        for j in range(i, n):
            v = P[i, j] - Ph[i] * Ph[j] / s
            P[i, j] = v
            P[j, i] = v
    return True


EVIDENCE_CHANNELS = ("bicycle", "front")  # the corrections whose innovations weigh the two models


class FusedFilter:
    """The extended Kalman filter on x = [vx, vy, b_ax, b_ay, b_r, k_c] (module docstring); plain numbers only.

    ``axle_stiffness_n_per_rad``: (C_f, C_r) of the linear bicycle model, or ``None`` for no bicycle correction.
    """

    def __init__(self, vehicle: VehicleConstants, noise: FusedNoise = FusedNoise(), *,
                 axle_stiffness_n_per_rad: tuple[float, float] | None = None) -> None:
        self.vehicle, self.noise = vehicle, noise
        self.stiffness = None if axle_stiffness_n_per_rad is None else tuple(map(float, axle_stiffness_n_per_rad))
        self.bicycle_form = noise.bicycle_form
        if self.bicycle_form == "auto":
            self.bicycle_form = "rear" if self.stiffness is not None and understeer_gradient(
                vehicle, self.stiffness) > 0.0 else "both"
        half = 0.5 * vehicle.track_m
        self._y = (half, -half, half, -half)  # FL, FR, RL, RR
        n = noise
        self._q = np.array([n.q_v_mps ** 2, n.q_v_mps ** 2, n.q_bias_a_mps2_rts ** 2 * DT_S,
                            n.q_bias_a_mps2_rts ** 2 * DT_S, n.q_bias_r_radps_rts ** 2 * DT_S,
                            n.q_stiffness_rts ** 2 * DT_S])
        self._h_vx = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        self._h_vy = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
        self._h_kin = np.array([0.0, 1.0, 0.0, 0.0, vehicle.cg_to_rear_m, 0.0])
        self._h_bike = np.zeros(6)
        self.reset()

    def reset(self) -> None:
        n = self.noise
        self.x = np.zeros(6)
        self.x[5] = 1.0
        self.P = np.diag([n.p0_v_mps ** 2, n.p0_v_mps ** 2, n.p0_bias_a_mps2 ** 2, n.p0_bias_a_mps2 ** 2,
                          n.p0_bias_r_radps ** 2, n.p0_stiffness ** 2])
        self.started = False
        self._imu = (0.0, 0.0, 0.0)
        self._wheels: list[float] | None = None
        self.rejected = 0  # wheel and bicycle corrections refused by the gates (counted, shown by the caller)
        self._refused = {"wheels": 0, "bicycle": 0, "front": 0}  # refusals in a row
        self._r_last: float | None = None  # the previous sample's gyro reading (the yaw acceleration)
        self.loglik = 0.0  # log-likelihood of its bicycle innovations while ``evidence`` (the model check)
        self.evidence = False

    # --- prediction ---------------------------------------------------------------------------------------

    def start(self, omega: list[float], delta: float, r_m: float) -> None:
        """Initialise vx from the mean wheel speed and vy from zero rear slip (first good sample)."""
        vx = sum(self._corner_vx(omega, delta, r_m, 0.0)) / 4.0
        self.x[0] = vx
        self.x[1] = self.vehicle.cg_to_rear_m * r_m if vx > 0.5 else 0.0
        self.started = True

    def predict(self, ax_m: float, ay_m: float, r_m: float, dt: float = DT_S) -> None:
        _predict(self.x, self.P, self._q, ax_m, ay_m, r_m, dt)
        self._imu = (ax_m, ay_m, r_m)

    def coast(self) -> None:
        """Predict one step with the last good IMU sample (a missing sample)."""
        self.predict(*self._imu)
        self._r_last = None

    # --- corrections --------------------------------------------------------------------------------------

    def update(self, h: np.ndarray, innovation: float, variance: float, gate: float | None = None,
               channel: str | None = None, may_reset: bool = True) -> bool:
        """Scalar EKF update with row ``h`` (shape (6,)); refused (False) when |innovation| exceeds ``gate`` sigmas.

        A gated ``channel`` refused ``gate_reset_steps`` times in a row is taken ungated once, the velocities'
        variance first raised by ``p0_v_mps**2`` (the state is suspect): a wrong state must not lock out the very
        correction that would bring it back."""
        if self.evidence and channel in EVIDENCE_CHANNELS:
            s = float(variance) + float(h @ self.P @ h)
            if s > 0.0 and math.isfinite(innovation):
                self.loglik -= 0.5 * (math.log(s) + min(innovation * innovation / s, self.noise.gate_sigmas ** 2))
        if channel is not None and may_reset and self._refused[channel] >= self.noise.gate_reset_steps:
            gate = None
            self.P[0, 0] += self.noise.p0_v_mps ** 2
            self.P[1, 1] += self.noise.p0_v_mps ** 2
        ok = _update(self.x, self.P, h, float(innovation), float(variance), -1.0 if gate is None else float(gate))
        if channel is not None:
            self._refused[channel] = 0 if ok else self._refused[channel] + 1
        if not ok:
            self.rejected += 1
        return ok

    def _corner_vx(self, omega, delta: float, r: float, vy: float) -> list[float]:
        v, a = self.vehicle, self.vehicle.cg_to_front_m
        c, s = math.cos(delta), math.sin(delta)
        R, y = v.wheel_radius_m, self._y
        return [(R * omega[0] - s * (vy + a * r)) / c + r * y[0], (R * omega[1] - s * (vy + a * r)) / c + r * y[1],
                R * omega[2] + r * y[2], R * omega[3] + r * y[3]]

    def update_wheels(self, omega: list[float], delta: float, r_m: float, ax_m: float) -> bool:
        """vx from the wheels that do not slip (module docstring); False when none is usable."""
        n = self.noise
        x = self.x
        vx = float(x[0])
        corner = self._corner_vx(omega, delta, r_m - float(x[4]), float(x[1]))
        prev, self._wheels = self._wheels, corner
        if prev is None:
            ok = corner
        else:
            margin = n.wheel_accel_margin_mps2
            ok = [c for c, p in zip(corner, prev) if abs((c - p) / DT_S - ax_m) <= margin]
            if not ok:
                return False
        if ax_m < -AX_BAND_MPS2:
            z = max(ok)
        elif ax_m > AX_BAND_MPS2:
            z = min(ok)
        else:
            z = sum(ok) / len(ok)
        sigma = n.wheel_mps + n.wheel_slip_per_mps2 * abs(ax_m) * abs(vx)
        return self.update(self._h_vx, z - vx, sigma * sigma, n.gate_sigmas, "wheels")

    def update_bicycle(self, delta: float, ay_m: float, r_m: float) -> bool:
        """The linear tires against the measured motion (u >= u_min, ``bicycle_form``), else vy = b r."""
        n, v = self.noise, self.vehicle
        vx, vy, br = float(self.x[0]), float(self.x[1]), float(self.x[4])
        r = r_m - br
        r_last, self._r_last = self._r_last, r_m
        if vx < n.u_min_mps:
            return self.update(self._h_kin, v.cg_to_rear_m * r - vy, n.kinematic_vy_mps ** 2)
        if self.stiffness is None:
            return False
        kc = float(self.x[5])
        c_f, c_r = kc * self.stiffness[0], kc * self.stiffness[1]
        a, b, m = v.cg_to_front_m, v.cg_to_rear_m, v.mass_kg
        learn = n.stiffness_ay_min_mps2 <= abs(ay_m) <= n.stiffness_ay_max_mps2
        may_reset = abs(ay_m) < n.gate_reset_ay_mps2
        h = self._h_bike
        if self.bicycle_form == "both":  # m a_y = F_yf + F_yr (eq. 4.3-4.4)
            pred = (c_f * (delta - (vy + a * r) / vx) + c_r * (b * r - vy) / vx) / m
            h[0] = (c_f * (vy + a * r) - c_r * (b * r - vy)) / (m * vx * vx)
            h[1] = -(c_f + c_r) / (m * vx)
            h[4] = (c_f * a - c_r * b) / (m * vx)
            h[5] = pred / kc if learn else 0.0
            sigma = n.bicycle_ay_mps2 + n.bicycle_ay_growth * abs(ay_m)
            ok = self.update(h, ay_m - pred, sigma * sigma, n.gate_sigmas, "bicycle", may_reset=may_reset)
        elif r_last is None:  # no yaw acceleration yet (the first sample, or after a gap)
            return False
        else:
            # each axle's force from the measured motion (eq. 4.2), F_yf = (b m a_y + I_z r') / L and
            # F_yr = (a m a_y - I_z r') / L, as the acceleration of its share of the mass (m b / L, m a / L),
            # against its linear tire; the yaw acceleration r' differenced from the gyro (its noise in the floor)
            L, iz = a + b, v.yaw_inertia_kgm2
            r_dot = (r_m - r_last) / DT_S
            ok = True
            if self.bicycle_form == "axles":
                g = L / (m * b)
                pred = g * c_f * (delta - (vy + a * r) / vx)
                ok = self._axle_update(ay_m + iz * r_dot / (m * b), pred, g * c_f * (vy + a * r) / (vx * vx),
                                       -g * c_f / vx, g * c_f * a / vx, kc, learn, iz, m * b, "front", may_reset)
                vx, vy, r = float(self.x[0]), float(self.x[1]), r_m - float(self.x[4])
                kc = float(self.x[5])
                c_r = kc * self.stiffness[1]
            g = L / (m * a)
            pred = g * c_r * (b * r - vy) / vx
            ok = self._axle_update(ay_m - iz * r_dot / (m * a), pred, -pred / vx, -g * c_r / vx, -g * c_r * b / vx,
                                   kc, learn, iz, m * a, "bicycle", may_reset) and ok
        self.x[5] = min(max(float(self.x[5]), STIFFNESS_RANGE[0]), STIFFNESS_RANGE[1])
        return ok

    def _axle_update(self, z: float, pred: float, d_vx: float, d_vy: float, d_br: float, kc: float, learn: bool,
                     iz: float, m_arm: float, channel: str, may_reset: bool) -> bool:
        """One axle's correction: its measured acceleration ``z`` against the linear tire's ``pred``, with the
        Jacobian entries for vx, vy, b_r (k_c's is pred / k_c); the yaw-acceleration noise enters as
        I_z r' / ``m_arm`` (m times the other axle's lever arm)."""
        n, h = self.noise, self._h_bike
        h[0], h[1], h[4] = d_vx, d_vy, d_br
        h[5] = pred / kc if learn else 0.0
        sigma = math.hypot(n.axle_ay_mps2 + n.axle_ay_growth * abs(z), n.yaw_accel_radps2 * iz / m_arm)
        return self.update(h, z - pred, sigma * sigma, n.gate_sigmas, channel, may_reset=may_reset)

    def update_vy(self, value: float, sigma: float) -> bool:
        """A direct pseudo-measurement of vy (the kernel estimate) with standard deviation ``sigma``."""
        return self.update(self._h_vy, value - float(self.x[1]), sigma * sigma)


def understeer_gradient(vehicle: VehicleConstants, axle_stiffness_n_per_rad: tuple[float, float]) -> float:
    """The understeer gradient K_us = m / L (b / C_f - a / C_r), rad per m/s^2: > 0, the car understeers."""
    c_f, c_r = axle_stiffness_n_per_rad
    a, b = vehicle.cg_to_front_m, vehicle.cg_to_rear_m
    return vehicle.mass_kg / (a + b) * (b / c_f - a / c_r)


def vy_interval_extra(noise: FusedNoise, disagreement2, vy):
    """The vy variance model's terms beyond the covariance (m/s)^2 (module docstring); floats or arrays alike."""
    return (noise.interval_disagreement ** 2 * disagreement2 + noise.interval_floor_mps ** 2
            + (noise.interval_relative * vy) ** 2)


def calibrate_vy_interval(logs, *, coverage: float = 0.95, covariance: float = 1.0) -> dict:
    """Fit the vy interval settings on logs with a known truth (the fit data, never a log being scored).

    ``logs``: per log a tuple (error, var_vy, disagreement2, vy) of arrays of shape (n_i,) over its valid samples:
    fused vy - true vy, the filter's vy variance, the running mean square kernel-filter disagreement, the fused vy.
    Two steps: (1) the variance model's weights (``interval_disagreement``, ``interval_floor_mps``,
    ``interval_relative``; ``interval_covariance`` held at ``covariance``) such that on every log the mean of
    error^2 / s^2 is near 1 (least squares of its log over the logs: each log calibrated, not the pooled samples,
    which one bad log would rule); (2) ``interval_z``, a conformal quantile: the median over the logs of each
    log's ``coverage`` quantile of |error| / s (a typical log covers ``coverage``). Returns those five settings."""
    from scipy.optimize import minimize

    logs = [tuple(np.asarray(a, dtype=float) for a in log) for log in logs if len(log[0])]
    if not logs:
        raise ValueError("calibrate_vy_interval: no log with a valid sample")

    e, var, d2, vy = (np.concatenate([log[i] for log in logs]) for i in range(4))
    starts = np.cumsum([0] + [len(log[0]) for log in logs[:-1]])
    counts = np.array([len(log[0]) for log in logs], dtype=float)

    def s2(theta):
        w = np.exp(theta)
        return covariance ** 2 * var + w[0] * d2 + w[1] + w[2] * vy * vy

    def objective(theta):
        msq = np.add.reduceat(e * e / s2(theta), starts) / counts
        return float(np.mean(np.log(np.maximum(msq, 1e-12)) ** 2))

    best = None
    for start in (-4.0, -8.0):
        r = minimize(objective, np.full(3, start), method="Nelder-Mead",
                     options={"maxiter": 3000, "xatol": 1e-3, "fatol": 1e-9})
        if best is None or r.fun < best.fun:
            best = r
    w = np.sqrt(np.exp(best.x))
    ratio = np.abs(e) / np.sqrt(s2(best.x))
    z = float(np.median([np.quantile(ratio[a:a + int(c)], coverage) for a, c in zip(starts, counts)]))
    return {"interval_covariance": float(covariance), "interval_disagreement": float(w[0]),
            "interval_floor_mps": float(w[1]), "interval_relative": float(w[2]), "interval_z": z}


class FusedEstimator:
    """``--method fused``: the filter above with a kernel vy estimator (``kernel`` ``nw`` or ``gpr``) fitted on a
    reference store. Keyword ``kernel_overrides`` go to :class:`~estimator.core.KernelEstimator`."""

    def __init__(self, kernel: str = DEFAULT_KERNEL, config: str = "default", noise: FusedNoise = FusedNoise(),
                 **kernel_overrides) -> None:
        if kernel not in KERNELS:
            raise ValueError(f"FusedEstimator: kernel must be one of {KERNELS}, got {kernel!r}")
        self.kernel, self.config, self.noise = kernel, config, noise
        self.kernel_overrides = dict(kernel_overrides)
        self.method = "fused"
        self._fitted = False

    def __repr__(self) -> str:
        return f"FusedEstimator(kernel={self.kernel!r}, config={self.config!r})"

    def get_params(self) -> dict:
        return {"kernel": self.kernel, "config": self.config, "noise": self.noise, **self.kernel_overrides}

    def fit(self, store: ReferenceStore, healed: Sequence[ReferenceStore] = ()) -> FusedEstimator:
        """Fit the kernel vy estimator; its speed feature u is the filter's vx (``speed='log'`` fed by us).
        ``healed`` stores: the kernel's vy is ``store``'s unless a healed store's follows the IMU kinematics better
        (:class:`~velheal.estimator.arbiter.StoreArbiter`; ``kernel_`` is then the base store's estimator)."""
        self.arbiter_ = None
        if healed:
            self.arbiter_ = StoreArbiter("vy", self.kernel, self.config, speed="log",
                                         **self.kernel_overrides).fit(store, list(healed))
            self.kernel_ = self.arbiter_.estimators_[0]
        else:
            self.kernel_ = KernelEstimator("vy", self.kernel, self.config, speed="log",
                                           **self.kernel_overrides).fit(store)
        _predict(np.zeros(6), np.eye(6), np.zeros(6), 0.0, 0.0, 0.0, DT_S)  # compile here, not in the timed loop
        _update(np.zeros(6), np.eye(6), np.ones(6), 0.0, 1.0, -1.0)
        self._fitted = True
        return self

    def stream(self, vehicle: VehicleConstants, *, axle_stiffness_n_per_rad: tuple[float, float] | None = None
               ) -> FusedStream:
        if not self._fitted:
            raise RuntimeError(f"{self!r} is not fitted: call fit(store) first")
        return FusedStream(self, vehicle, axle_stiffness_n_per_rad)

    def predict(self, df: pd.DataFrame, vehicle: VehicleConstants, *,
                axle_stiffness_n_per_rad: tuple[float, float] | None = None, target: str = "vy") -> pd.DataFrame:
        """Every row of a logged test: the contract's columns for ``target`` plus :data:`FUSED_COLUMNS`.

        Reads only ``t`` and the measured channels (never ``vx`` or ``vy``). ``attrs``: ``elapsed_s``, ``rejected``
        (corrections refused by the gates), ``noise`` (the settings used)."""
        if target not in ("vx", "vy"):
            raise ValueError(f"predict: target must be 'vx' or 'vy', got {target!r}")
        stream = self.stream(vehicle, axle_stiffness_n_per_rad=axle_stiffness_n_per_rad)
        rows, elapsed = stream_rows(stream, df, ["t", *SAMPLE_COLUMNS])
        out = results_frame(rows, target)
        out.attrs.update(elapsed_s=elapsed, rejected=stream.filter.rejected, noise=self.noise.describe())
        return out


def results_frame(rows: list[FusedResult], target: str) -> pd.DataFrame:
    """Fused results as the contract's estimate frame for ``target`` plus :data:`FUSED_COLUMNS`."""
    r = pd.DataFrame(rows, columns=list(FusedResult._fields))
    key = target
    out = pd.DataFrame({
        "t": r["t"], "estimate": r[key], "lower": r[f"{key}_lower"], "upper": r[f"{key}_upper"],
        "n_ellipsoid": r["n_ellipsoid"].astype(np.int64), "n_used": r["n_used"].astype(np.int64),
        "valid": r["valid"].astype(bool), "extrapolating": r["extrapolating"].astype(bool),
        "reason": np.where(r["valid"].astype(bool), "", "fused: no estimate (filter not started or a non-finite "
                                                       "sample)"),
        "vx_est": r["vx"], "vx_lower": r["vx_lower"], "vx_upper": r["vx_upper"],
        "vy_est": r["vy"], "vy_lower": r["vy_lower"], "vy_upper": r["vy_upper"], "kernel_vy": r["kernel_vy"],
        "model_weight": r["model_weight"],
    })
    return out


class FusedStream:
    """Streaming twin of :meth:`FusedEstimator.predict`: ``step(sample)`` per 40 Hz sample, never raises."""

    def __init__(self, est: FusedEstimator, vehicle: VehicleConstants,
                 axle_stiffness_n_per_rad: tuple[float, float] | None) -> None:
        self.est = est
        self.vehicle = vehicle
        self.filter = FusedFilter(vehicle, est.noise, axle_stiffness_n_per_rad=axle_stiffness_n_per_rad)
        tau = est.noise.model_check_tau_s
        self.alt = (FusedFilter(vehicle, est.noise.alternative(), axle_stiffness_n_per_rad=axle_stiffness_n_per_rad)
                    if tau > 0.0 else None)  # the second model (module docstring)
        self._forget = math.exp(-DT_S / tau) if tau > 0.0 else 1.0
        self.alt_weight = 0.5 if tau > 0.0 else 0.0  # the second model's weight after the last sample
        self._arbiter = getattr(est, "arbiter_", None)  # healed stores arbitrated in the kernel (fit's ``healed``)
        self.kernel = (est.kernel_ if self._arbiter is None else self._arbiter).stream(vehicle)
        self._gpr = est.kernel == "gpr"
        self._lo, self._hi = est.kernel_.y_range_
        n = est.noise
        self._neighbourhood = not self._gpr and (n.kernel_spread_gain > 0.0 or n.kernel_distance_mps > 0.0)
        self._confidence = (0, 0.0, 0.0, -1)  # (calls until the next neighbour search, NW's spread and distance
        #                                    terms, the store they were searched in)
        self.disagreement2 = 0.0  # running mean square (m/s)^2 of kernel vy - filter vy over interval_tau_s
        self._smooth = min(DT_S / n.interval_tau_s, 1.0)
        self.failures = 0  # numerical failures caught in step (counted, shown by the caller)
        self._p_corrected = 0.0  # the vy variance after the last corrected sample (coasting adds to it)
        self._interval = est.noise.for_form(self.filter.bicycle_form)  # the vy interval model of this form

    def kernel_sigma(self, k) -> float:
        """Standard deviation (m/s) given to the kernel's vy ``k`` (a :class:`~estimator.core.StepResult`) by the
        first model; :meth:`kernel_sigmas` gives both.

        Floor (what no neighbourhood sees: the simulator-to-car mismatch) plus the neighbourhood's own doubt:
        GPR its predictive standard deviation; NW a thin ellipsoid (n_ellipsoid), the disagreement of the store
        rows nearest to the query (their vy spread) and how far away they are (their mean distance in ellipsoid
        radii: the store does not cover the query; on simulator logs the kernel's error grows about as its square);
        times ``kernel_extrapolation_factor`` outside the store's bounds."""
        return self.kernel_sigmas(k)[0]

    def kernel_sigmas(self, k) -> tuple[float, float]:
        """The kernel's standard deviation for the first model and for the second (NW without the distance term,
        GPR with ``alt_kernel_gpr_gain``)."""
        n = self.est.noise
        if self._gpr and math.isfinite(k.upper):
            sigma = n.kernel_floor_mps + n.kernel_gpr_gain * (k.upper - k.lower) / (2.0 * Z95)
            alt = n.kernel_floor_mps + n.alt_kernel_gpr_gain * (k.upper - k.lower) / (2.0 * Z95)
        else:
            sigma = alt = n.kernel_floor_mps + n.kernel_count_mps / math.sqrt(max(k.n_ellipsoid, 1))
            if self._neighbourhood and self.kernel.last_features is not None:
                spread, distance = self._neighbourhood_terms()
                sigma, alt = sigma + (spread + distance), alt + spread
        if k.extrapolating:
            sigma, alt = sigma * n.kernel_extrapolation_factor, alt * n.kernel_extrapolation_factor
        return sigma, alt

    def _neighbourhood_terms(self) -> tuple[float, float]:
        """NW's spread and distance terms (m/s), from its ``kernel_neighbours`` nearest store rows, searched every
        ``kernel_confidence_every`` calls (the exact k-nearest search in the kernel's own tree; held between)."""
        left, spread, distance, searched = self._confidence
        arbitrated = self._arbiter is not None
        store = self.kernel.chosen if arbitrated else 0
        if left <= 0 or store != searched:  # in the store the kernel's vy came from
            n = self.est.noise
            kern = self.kernel.chosen_estimator if arbitrated else self.est.kernel_
            z = np.ascontiguousarray(kern.selector_.scaled(self.kernel.last_features), dtype=float)
            idx, d2, _n, _cap = _tree_query(kern.selector_.rotated().arrays, z, MODE_NEIGHBOURS, n.kernel_neighbours,
                                            n.kernel_neighbours, math.inf)
            spread = n.kernel_spread_gain * float(kern.y_[idx].std())
            distance = n.kernel_distance_mps * float(np.sqrt(d2).mean()) ** n.kernel_distance_power
            left = n.kernel_confidence_every
        self._confidence = (left - 1, spread, distance, store)
        return spread, distance

    def step(self, sample: Mapping[str, float]) -> FusedResult:
        t = math.nan
        try:
            t = float(sample.get("t", math.nan))
            raw = [float(sample[c]) for c in SAMPLE_COLUMNS]
            ok = all(map(math.isfinite, raw))
        except (KeyError, TypeError, ValueError, AttributeError):
            ok = False
        if ok:
            try:
                return self._step(t, raw)
            except Exception:  # a numerical failure must not stop a 40 Hz loop: counted, then coasted
                self.failures += 1
        for g in self._filters():
            if g.started:
                g.coast()
        return self._result(t, math.nan, 0, 0, False, False)

    def _filters(self) -> list[FusedFilter]:
        return [self.filter] if self.alt is None else [self.filter, self.alt]

    def _step(self, t: float, raw: list[float]) -> FusedResult:
        swa, w_fl, w_fr, w_rl, w_rr, ax, ay, r = raw
        omega = [w_fl, w_fr, w_rl, w_rr]
        n = self.est.noise
        delta = swa / self.vehicle.steering_ratio
        filters = self._filters()
        evidence = abs(ay) < n.model_check_ay_mps2
        for g in filters:
            if not g.started:
                g.start(omega, delta, r)
            else:
                g.predict(ax, ay, r)
            g.update_wheels(omega, delta, r, ax)
            if evidence:  # old evidence fades as new arrives (a long turn past the linear range holds the weights)
                g.loglik *= self._forget
            g.evidence = evidence
        sample = dict(zip(SAMPLE_COLUMNS, raw))
        sample["t"], sample["vx"] = t, self.mean(0)
        k = self.kernel.step(sample)
        for g in filters:
            g.update_bicycle(delta, ay, r)
            g.evidence = False
        if k.valid:
            sigmas = self.kernel_sigmas(k)
            doubt = n.kernel_disagreement_gain * math.sqrt(self.disagreement2)
            for g, sigma in zip(filters, sigmas):
                g.update_vy(k.estimate, math.hypot(sigma, doubt))
        for g in filters:
            if not (math.isfinite(g.x[0]) and math.isfinite(g.x[1])):
                raise FloatingPointError("non-finite fused state")
        if self.alt is not None:  # the second model's weight: the likelihood ratio of the bicycle innovations
            odds = self.alt.loglik - self.filter.loglik
            self.alt_weight = 1.0 / (1.0 + math.exp(-odds)) if odds > -700.0 else 0.0
        vy = self.mean(1)
        if k.valid:
            self.disagreement2 += self._smooth * ((k.estimate - vy) ** 2 - self.disagreement2)
        if n.kernel_feed_filter:
            self.kernel.set_previous(min(max(vy, self._lo), self._hi))
        return self._result(t, k.estimate, k.n_ellipsoid, k.n_used, True, k.extrapolating)

    def mean(self, i: int) -> float:
        """State ``i`` of the mixture (the first filter's alone without the second model)."""
        if self.alt is None:
            return float(self.filter.x[i])
        w = self.alt_weight
        return (1.0 - w) * float(self.filter.x[i]) + w * float(self.alt.x[i])

    def variance(self, i: int) -> float:
        """Variance of state ``i`` of the mixture: the weighted variances and the spread of the means."""
        if self.alt is None:
            return float(self.filter.P[i, i])
        w, m = self.alt_weight, self.mean(i)
        return ((1.0 - w) * (float(self.filter.P[i, i]) + (float(self.filter.x[i]) - m) ** 2)
                + w * (float(self.alt.P[i, i]) + (float(self.alt.x[i]) - m) ** 2))

    def _result(self, t: float, kernel_vy: float, n_ell: int, n_used: int, valid: bool, extrap: bool) -> FusedResult:
        f = self.filter
        if not f.started:
            nan = math.nan
            return FusedResult(t, nan, nan, nan, nan, nan, nan, nan, 0, 0, False, False)
        n = self._interval
        p_vy = self.variance(1)
        if valid:
            self._p_corrected = p_vy
        coasting = max(p_vy - self._p_corrected, 0.0)  # what the missing samples added, at full weight
        vx, vy = self.mean(0), self.mean(1)
        vx_lo, vx_hi = _interval(vx, self.variance(0), 0.0, self.est.noise.interval_scale, Z95)
        vy_lo, vy_hi = _interval(vy, p_vy, vy_interval_extra(n, self.disagreement2, vy) + coasting,
                                 n.interval_covariance, n.interval_z)
        return FusedResult(t, vx, vx_lo, vx_hi, vy, vy_lo, vy_hi, kernel_vy, int(n_ell), int(n_used), valid, extrap,
                           self.alt_weight)


def _interval(mean: float, var: float, extra_var: float, scale: float, z: float) -> tuple[float, float]:
    """+-``z`` sqrt((``scale`` sigma)^2 + ``extra_var``) about ``mean`` (``extra_var``: what the covariance cannot
    see, e.g. the disagreement with the kernel)."""
    half = z * math.sqrt(scale ** 2 * max(var, 0.0) + max(extra_var, 0.0))
    return mean - half, mean + half


load_without_refresh(*list(globals().values()))  # cached builds load without numba's registries

__all__ = ["FUSED_COLUMNS", "KERNELS", "FusedEstimator", "FusedFilter", "FusedNoise", "FusedResult", "FusedStream",
           "calibrate_vy_interval", "results_frame", "vy_interval_extra"]
