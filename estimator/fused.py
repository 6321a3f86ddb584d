"""The fused estimator (``--method fused``): vx and vy from the IMU's kinematics, corrected by the wheel speeds, the
linear bicycle model where it holds and a kernel estimate of vy weighted by its confidence.

State x = [vx, vy, b_ax, b_ay, b_r] (m/s, m/s, m/s^2, m/s^2, rad/s). Prediction, the kinematics at the CG driven by
the measured accelerometer and gyro (exact for a rigid body on a level road; a constant bank or grade and the
sensors' constant offsets are taken up by the bias states):

    r = r_m - b_r,   vx' = (a_x,m - b_ax) + r vy,   vy' = (a_y,m - b_ay) - r vx        (explicit Euler per step)

Scalar corrections, each a pseudo-measurement with its own variance (extended Kalman filter, sequential updates):

* wheels: each wheel's rolling speed moved to the CG, vx_i = (R_e w_i - sin(delta)(vy + a r)) / cos(delta) + r y_i
  (front) and R_e w_i + r y_i (rear); braking (a_x,m < -band): the largest (the wheel that slips least), driving
  (> +band): the smallest, otherwise their mean. Rejected while it slips: its acceleration disagrees with a_x,m by
  more than ``wheel_accel_margin_mps2`` or its innovation leaves the ``gate_sigmas`` gate. Its variance grows with
  the longitudinal slip a driven or braked wheel needs, proportional to |a_x| vx.
* bicycle (u >= ``u_min_mps``): the lateral acceleration the linear tires give,
  a_y = [C_f (delta - (vy + a r)/vx) + C_r (b r - vy)/vx] / m (eq. 4.3-4.4), against the measured a_y, with a
  standard deviation that grows with |a_y| (the tires leave their linear range), gated like the wheels; below
  ``u_min_mps`` vy = b r (zero rear slip). A gate that has refused ``gate_reset_steps`` corrections in a row lets
  the next one through with the velocities' variance raised (for the bicycle only below
  ``gate_reset_ay_mps2``, where the linear tires hold on any road): a wrong state cannot lock out its own cure.
* kernel: the NW or GPR vy on the reference store, fed the filter's own vx (as its speed u) and previous vy. Its
  standard deviation: ``kernel_floor_mps`` (the simulator-to-car mismatch the neighbours cannot see) plus, for NW,
  ``kernel_count_mps / sqrt(n_ellipsoid)`` (a thin neighbourhood), for GPR its own predictive one, times
  ``kernel_extrapolation_factor`` outside the store's bounds.

The 95 % interval of each target is +-1.96 sigma of the state covariance times ``interval_scale``. A sample with
a missing or non-finite channel is flagged ``valid=False``: the filter predicts through it with the last good IMU
sample and recovers. The noise settings (:class:`FusedNoise` defaults) were fitted once on simulator data, never on a log being
estimated (``tools/fit_fused_noise.py``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import NamedTuple

import numba
import numpy as np
import pandas as pd

from .core import SAMPLE_COLUMNS, KernelEstimator
from .features import DT_S, VehicleConstants
from .gpr import Z95
from .store import ReferenceStore

KERNELS = ("nw", "gpr")
FUSED_COLUMNS = ("vx_est", "vx_lower", "vx_upper", "vy_est", "vy_lower", "vy_upper", "kernel_vy")
AX_BAND_MPS2 = 0.5  # |a_x| below this counts as free rolling


@dataclass(frozen=True)
class FusedNoise:
    """Noise settings of the fused filter (standard deviations, SI units; ``q_*`` per sample step or per
    sqrt(s) as named). Defaults fitted on simulator data (``tools/fit_fused_noise.py``)."""

    q_v_mps: float = 0.003  # velocity random walk per step (accelerometer noise, unmodelled roll and pitch)
    q_bias_a_mps2_rts: float = 0.003  # accelerometer-bias random walk per sqrt(s)
    q_bias_r_radps_rts: float = 0.0005  # gyro-bias random walk per sqrt(s)
    p0_v_mps: float = 0.5
    p0_bias_a_mps2: float = 0.3
    p0_bias_r_radps: float = 0.01
    wheel_mps: float = 0.05  # a free-rolling wheel's speed noise at the CG
    wheel_slip_per_mps2: float = 0.02  # + this x |a_x| x vx: slip of a driven or braked wheel
    wheel_accel_margin_mps2: float = 6.0  # |wheel acceleration - a_x| beyond this: the wheel slips
    gate_sigmas: float = 4.0  # innovation gate of the wheel and bicycle corrections
    gate_reset_steps: int = 20  # after this many refusals in a row the next correction is taken ungated
    gate_reset_ay_mps2: float = 1.0  # the bicycle's reset only below this |a_y| (where the linear tires hold)
    bicycle_ay_mps2: float = 0.015  # linear-tire a_y error at small a_y
    bicycle_ay_growth: float = 0.1  # + this x |a_y| (share of the measured a_y the linear tires get wrong)
    u_min_mps: float = 3.0  # below it the bicycle model is replaced by vy = b r
    kinematic_vy_mps: float = 0.1  # error of vy = b r at low speed
    kernel_floor_mps: float = 0.015
    kernel_count_mps: float = 0.25  # NW: + this / sqrt(n_ellipsoid)
    kernel_extrapolation_factor: float = 2.0
    interval_scale: float = 7.54  # reported 95 % half-width = this x 1.96 sigma (fitted for coverage; gain unchanged)

    def __post_init__(self) -> None:
        if not (isinstance(self.gate_reset_steps, int) and self.gate_reset_steps >= 1):
            raise ValueError(f"FusedNoise: gate_reset_steps must be an integer >= 1, got {self.gate_reset_steps!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"FusedNoise: {f.name} must be a finite number >= 0, got {v!r}")
        for name in ("q_v_mps", "p0_v_mps", "p0_bias_a_mps2", "p0_bias_r_radps", "wheel_mps", "gate_sigmas",
                     "bicycle_ay_mps2", "u_min_mps", "kinematic_vy_mps", "kernel_floor_mps", "interval_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FusedNoise: {name} must be positive")

    def describe(self) -> str:
        return ", ".join(f"{k}={v:g}" for k, v in asdict(self).items())


class FusedResult(NamedTuple):
    """One fused step: both targets with their 95 % intervals, the kernel's own vy and its neighbourhood."""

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


@numba.njit(cache=True)
def _predict(x, P, q, ax_m, ay_m, r_m, dt):
    vx, vy, bax, bay, br = x[0], x[1], x[2], x[3], x[4]
    r = r_m - br
    x[0] = vx + dt * (ax_m - bax + r * vy)
    x[1] = vy + dt * (ay_m - bay - r * vx)
    F = np.eye(5)
    F[0, 1], F[0, 2], F[0, 4] = dt * r, -dt, -dt * vy
    F[1, 0], F[1, 3], F[1, 4] = -dt * r, -dt, dt * vx
    T = np.zeros((5, 5))
    for i in range(5):
        for j in range(5):
            acc = 0.0
            for k in range(5):
                acc += F[i, k] * P[k, j]
            T[i, j] = acc
    for i in range(5):
        for j in range(5):
            acc = 0.0
            for k in range(5):
                acc += T[i, k] * F[j, k]
            P[i, j] = acc
    for i in range(5):
        P[i, i] += q[i] * (dt / DT_S)


@numba.njit(cache=True)
def _update(x, P, h, innovation, variance, gate):
    """Scalar EKF update in place; False (nothing changed) when |innovation| > gate sigmas (gate <= 0: none)."""
    Ph = np.zeros(5)
    for i in range(5):
        acc = 0.0
        for k in range(5):
            acc += P[i, k] * h[k]
        Ph[i] = acc
    s = variance
    for i in range(5):
        s += h[i] * Ph[i]
    if gate > 0.0 and innovation * innovation > gate * gate * s:
        return False
    for i in range(5):
        x[i] += Ph[i] / s * innovation
    for i in range(5):
        for j in range(i, 5):
            v = P[i, j] - Ph[i] * Ph[j] / s
            P[i, j] = v
            P[j, i] = v
    return True


class FusedFilter:
    """The extended Kalman filter on x = [vx, vy, b_ax, b_ay, b_r] (module docstring); plain numbers only.

    ``axle_stiffness_n_per_rad``: (C_f, C_r) of the linear bicycle model, or ``None`` for no bicycle correction.
    """

    def __init__(self, vehicle: VehicleConstants, noise: FusedNoise = FusedNoise(), *,
                 axle_stiffness_n_per_rad: tuple[float, float] | None = None) -> None:
        self.vehicle, self.noise = vehicle, noise
        self.stiffness = None if axle_stiffness_n_per_rad is None else tuple(map(float, axle_stiffness_n_per_rad))
        half = 0.5 * vehicle.track_m
        self._y = (half, -half, half, -half)  # FL, FR, RL, RR
        n = noise
        self._q = np.array([n.q_v_mps ** 2, n.q_v_mps ** 2, n.q_bias_a_mps2_rts ** 2 * DT_S,
                            n.q_bias_a_mps2_rts ** 2 * DT_S, n.q_bias_r_radps_rts ** 2 * DT_S])
        self._h_vx = np.array([1.0, 0.0, 0.0, 0.0, 0.0])
        self._h_vy = np.array([0.0, 1.0, 0.0, 0.0, 0.0])
        self._h_kin = np.array([0.0, 1.0, 0.0, 0.0, vehicle.cg_to_rear_m])
        self._h_bike = np.zeros(5)
        self.reset()

    def reset(self) -> None:
        n = self.noise
        self.x = np.zeros(5)
        self.P = np.diag([n.p0_v_mps ** 2, n.p0_v_mps ** 2, n.p0_bias_a_mps2 ** 2, n.p0_bias_a_mps2 ** 2,
                          n.p0_bias_r_radps ** 2])
        self.started = False
        self._imu = (0.0, 0.0, 0.0)
        self._wheels: list[float] | None = None
        self.rejected = 0  # wheel and bicycle corrections refused by the gates (counted, shown by the caller)
        self._refused = {"wheels": 0, "bicycle": 0}  # refusals in a row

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

    # --- corrections --------------------------------------------------------------------------------------

    def update(self, h: np.ndarray, innovation: float, variance: float, gate: float | None = None,
               channel: str | None = None, may_reset: bool = True) -> bool:
        """Scalar EKF update with row ``h`` (shape (5,)); refused (False) when |innovation| exceeds ``gate`` sigmas.

        A gated ``channel`` refused ``gate_reset_steps`` times in a row is taken ungated once, the velocities'
        variance first raised by ``p0_v_mps**2`` (the state is suspect): a wrong state must not lock out the very
        correction that would bring it back."""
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
        """The linear tires' lateral acceleration against the measured one (u >= u_min), else vy = b r."""
        n, v = self.noise, self.vehicle
        vx, vy, br = float(self.x[0]), float(self.x[1]), float(self.x[4])
        r = r_m - br
        if vx < n.u_min_mps:
            return self.update(self._h_kin, v.cg_to_rear_m * r - vy, n.kinematic_vy_mps ** 2)
        if self.stiffness is None:
            return False
        c_f, c_r = self.stiffness
        a, b, m = v.cg_to_front_m, v.cg_to_rear_m, v.mass_kg
        pred = (c_f * (delta - (vy + a * r) / vx) + c_r * (b * r - vy) / vx) / m
        h = self._h_bike
        h[0] = (c_f * (vy + a * r) - c_r * (b * r - vy)) / (m * vx * vx)
        h[1] = -(c_f + c_r) / (m * vx)
        h[4] = (c_f * a - c_r * b) / (m * vx)
        sigma = n.bicycle_ay_mps2 + n.bicycle_ay_growth * abs(ay_m)
        return self.update(h, ay_m - pred, sigma * sigma, n.gate_sigmas, "bicycle",
                           may_reset=abs(ay_m) < n.gate_reset_ay_mps2)

    def update_vy(self, value: float, sigma: float) -> bool:
        """A direct pseudo-measurement of vy (the kernel estimate) with standard deviation ``sigma``."""
        return self.update(self._h_vy, value - float(self.x[1]), sigma * sigma)

    def interval(self, i: int) -> tuple[float, float]:
        """95 % interval of state ``i``: +-1.96 sigma x ``interval_scale`` (the pseudo-measurements' errors last
        seconds, not one sample, so the covariance of a filter that takes them as white is too small)."""
        half = self.noise.interval_scale * Z95 * math.sqrt(max(float(self.P[i, i]), 0.0))
        v = float(self.x[i])
        return v - half, v + half


class FusedEstimator:
    """``--method fused``: the filter above with a kernel vy estimator (``kernel`` ``nw`` or ``gpr``) fitted on a
    reference store. Keyword ``kernel_overrides`` go to :class:`~estimator.core.KernelEstimator`."""

    def __init__(self, kernel: str = "nw", config: str = "default", noise: FusedNoise = FusedNoise(),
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

    def fit(self, store: ReferenceStore) -> FusedEstimator:
        """Fit the kernel vy estimator; its speed feature u is the filter's vx (``speed='log'`` fed by us)."""
        self.kernel_ = KernelEstimator("vy", self.kernel, self.config, speed="log", **self.kernel_overrides).fit(store)
        _predict(np.zeros(5), np.eye(5), np.zeros(5), 0.0, 0.0, 0.0, DT_S)  # compile here, not in the timed loop
        _update(np.zeros(5), np.eye(5), np.ones(5), 0.0, 1.0, -1.0)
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
        cols = ["t", *SAMPLE_COLUMNS]
        missing = [c for c in cols if c not in df.columns]
        if missing:
            raise ValueError(f"predict: missing column(s) {', '.join(missing)}")
        stream = self.stream(vehicle, axle_stiffness_n_per_rad=axle_stiffness_n_per_rad)
        arrays = [df[c].to_numpy(dtype=float).tolist() for c in cols]
        started = time.perf_counter()
        rows = [stream.step(dict(zip(cols, values))) for values in zip(*arrays)]
        elapsed = time.perf_counter() - started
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
    })
    return out


class FusedStream:
    """Streaming twin of :meth:`FusedEstimator.predict`: ``step(sample)`` per 40 Hz sample, never raises."""

    def __init__(self, est: FusedEstimator, vehicle: VehicleConstants,
                 axle_stiffness_n_per_rad: tuple[float, float] | None) -> None:
        self.est = est
        self.vehicle = vehicle
        self.filter = FusedFilter(vehicle, est.noise, axle_stiffness_n_per_rad=axle_stiffness_n_per_rad)
        self.kernel = est.kernel_.stream(vehicle)
        self._gpr = est.kernel == "gpr"
        self._lo, self._hi = est.kernel_.y_range_
        self.failures = 0  # numerical failures caught in step (counted, shown by the caller)

    def step(self, sample: Mapping[str, float]) -> FusedResult:
        t = math.nan
        try:
            t = float(sample.get("t", math.nan))
            raw = [float(sample[c]) for c in SAMPLE_COLUMNS]
            ok = all(map(math.isfinite, raw))
        except (KeyError, TypeError, ValueError, AttributeError):
            ok = False
        f = self.filter
        if ok:
            try:
                return self._step(t, raw)
            except Exception:  # a numerical failure must not stop a 40 Hz loop: counted, then coasted
                self.failures += 1
        if f.started:
            f.coast()
        return self._result(t, math.nan, 0, 0, False, False)

    def _step(self, t: float, raw: list[float]) -> FusedResult:
        swa, w_fl, w_fr, w_rl, w_rr, ax, ay, r = raw
        omega = [w_fl, w_fr, w_rl, w_rr]
        f, n = self.filter, self.est.noise
        delta = swa / self.vehicle.steering_ratio
        if not f.started:
            f.start(omega, delta, r)
        else:
            f.predict(ax, ay, r)
        f.update_wheels(omega, delta, r, ax)
        sample = dict(zip(SAMPLE_COLUMNS, raw))
        sample["t"], sample["vx"] = t, float(f.x[0])
        k = self.kernel.step(sample)
        f.update_bicycle(delta, ay, r)
        if k.valid:
            if self._gpr and math.isfinite(k.upper):
                sigma = n.kernel_floor_mps + (k.upper - k.lower) / (2.0 * Z95)
            else:
                sigma = n.kernel_floor_mps + n.kernel_count_mps / math.sqrt(max(k.n_ellipsoid, 1))
            if k.extrapolating:
                sigma *= n.kernel_extrapolation_factor
            f.update_vy(k.estimate, sigma)
        if not (math.isfinite(f.x[0]) and math.isfinite(f.x[1])):
            raise FloatingPointError("non-finite fused state")
        self.kernel.set_previous(min(max(float(f.x[1]), self._lo), self._hi))
        return self._result(t, k.estimate, k.n_ellipsoid, k.n_used, True, k.extrapolating)

    def _result(self, t: float, kernel_vy: float, n_ell: int, n_used: int, valid: bool, extrap: bool) -> FusedResult:
        f = self.filter
        if not f.started:
            nan = math.nan
            return FusedResult(t, nan, nan, nan, nan, nan, nan, nan, 0, 0, False, False)
        vx_lo, vx_hi = f.interval(0)
        vy_lo, vy_hi = f.interval(1)
        return FusedResult(t, float(f.x[0]), vx_lo, vx_hi, float(f.x[1]), vy_lo, vy_hi, kernel_vy, int(n_ell),
                           int(n_used), valid, extrap)


__all__ = ["FUSED_COLUMNS", "KERNELS", "FusedEstimator", "FusedFilter", "FusedNoise", "FusedResult", "FusedStream",
           "results_frame"]
