"""Model-based velocity observers, the ``kf`` baselines: a linear bicycle-model Kalman filter for vy and the
wheel-speed estimate of vx.

Both read the contract's estimation columns (t, swa, omega_fl, omega_fr, omega_rl, omega_rr, ax, ay, yaw_rate)
from a pandas DataFrame and return numpy arrays; both also run one sample at a time (``step(sample)``, a mapping
or a DataFrame row) with results equal to the batch, which is the streaming loop.

Wheel-speed vx (``WheelSpeedVx``). Each wheel's rolling speed R_e omega is moved to the CG: a rear wheel rolls at
vx - r y_i, so vx_i = R_e omega_i + r y_i exactly; a steered front wheel rolls at cos(delta)(vx - r y_i) +
sin(delta)(vy + a r), so vx_i = (R_e omega_i - sin(delta) a r) / cos(delta) + r y_i, neglecting the unknown
vy tan(delta). Then, by the accelerometer's a_x (dead band +-AX_DEAD_BAND_MPS2):
* braking (a_x < -band): the largest vx_i (the wheel that slips least);
* driving (a_x > +band): the mean of the non-driven axle; all-wheel drive: the smallest vx_i;
* otherwise (free rolling, cruising): the mean of the non-driven axle; all-wheel drive: the mean of all four.
Under free rolling it is exact on the rear axle (fwd) and off by at most |vy tan(delta)| on the front.

Bicycle Kalman filter (``BicycleKalmanFilter``). State x = [vy, r], the linear single-track model of eq. 4.4 at
the measured speed u (the wheel-speed vx above) with the axle stiffnesses ``Vehicle.axle_cornering_stiffness``,
input delta = swa / steering_ratio, discretised exactly (zero-order hold, matrix exponential) over each sample
interval (25 ms at 40 Hz). Measurements: yaw rate r and lateral acceleration, predicted by the model as
a_y = v_dot + u r = A[0] x + B[0] delta + u r. Noise (``KalmanTuning``): process noise on vy and r per step
stands for the tire nonlinearity and parameter error the linear model does not have; measurement noise is
automotive-grade gyro and accelerometer noise. Below ``u_min`` (2 m/s) the model (which divides by u) is not
used: vy = b r, the kinematic value with zero rear slip, and the filter restarts from there.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from .bicycle import state_matrices
from .vehicle import Vehicle

OMEGA_COLUMNS = ("omega_fl", "omega_fr", "omega_rl", "omega_rr")
AX_DEAD_BAND_MPS2 = 0.5  # |a_x| below this counts as free rolling


@dataclass(frozen=True)
class KalmanTuning:
    """Noise standard deviations of the bicycle Kalman filter, per sample step (SI units)."""

    q_vy: float = 0.05  # m/s per step: process noise on vy (model error of the linear tires)
    q_r: float = 0.01  # rad/s per step: process noise on r
    sigma_r: float = 0.005  # rad/s: gyro noise
    sigma_ay: float = 0.1  # m/s^2: accelerometer noise (and road-bank and roll errors)
    p0_vy: float = 0.3  # m/s: initial uncertainty of vy
    p0_r: float = 0.05  # rad/s: initial uncertainty of r
    u_min: float = 2.0  # m/s: below it, vy = b r (kinematic)

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not v > 0:
                raise ValueError(f"Kalman tuning {k} must be positive, got {v}")


def _get(sample: Mapping[str, Any] | pd.Series, key: str) -> float:
    return float(sample[key])


class WheelSpeedVx:
    """vx (m/s) from the four wheel spins, the yaw rate, the steering and the accelerometer's a_x."""

    def __init__(self, vehicle: Vehicle):
        self.vehicle = vehicle
        self.a = vehicle.cg_to_front_m
        self.y = np.array([y for _, y in vehicle.corner_positions_m])  # FL, FR, RL, RR
        self.front_driven = vehicle.drivetrain == "fwd"
        self.awd = vehicle.drivetrain == "awd"

    def corner_vx(self, omega, delta, r) -> np.ndarray:
        """Each wheel's estimate of vx at the CG (m/s), shape (..., 4); omega (..., 4) rad/s, delta, r (...)."""
        omega = np.asarray(omega, dtype=float)
        delta = np.asarray(delta, dtype=float)[..., None]
        r = np.asarray(r, dtype=float)[..., None]
        v_roll = self.vehicle.wheel_radius_m * omega
        front = (v_roll[..., :2] - np.sin(delta) * self.a * r) / np.cos(delta)
        return np.concatenate([front, v_roll[..., 2:]], axis=-1) + r * self.y

    def estimate(self, omega, delta, r, ax) -> np.ndarray:
        """Vectorised vx (m/s) over samples: see the module docstring for the rule."""
        v = self.corner_vx(omega, delta, r)
        ax = np.asarray(ax, dtype=float)
        non_driven = v[..., 2:].mean(axis=-1) if self.front_driven else v[..., :2].mean(axis=-1)
        if self.awd:
            cruise, drive = v.mean(axis=-1), v.min(axis=-1)
        else:
            cruise = drive = non_driven
        return np.where(ax < -AX_DEAD_BAND_MPS2, v.max(axis=-1), np.where(ax > AX_DEAD_BAND_MPS2, drive, cruise))

    def _delta(self, swa):
        return np.asarray(swa, dtype=float) / self.vehicle.steering_ratio

    def run(self, frame: pd.DataFrame) -> np.ndarray:
        omega = frame[list(OMEGA_COLUMNS)].to_numpy(dtype=float)
        return self.estimate(omega, self._delta(frame["swa"].to_numpy(dtype=float)),
                             frame["yaw_rate"].to_numpy(dtype=float), frame["ax"].to_numpy(dtype=float))

    def step(self, sample: Mapping[str, Any] | pd.Series) -> float:
        omega = np.array([_get(sample, c) for c in OMEGA_COLUMNS])
        return float(self.estimate(omega, self._delta(_get(sample, "swa")), _get(sample, "yaw_rate"),
                                   _get(sample, "ax")))


def wheel_speed_vx(frame: pd.DataFrame, vehicle: Vehicle) -> np.ndarray:
    """vx (m/s) per sample from the wheel speeds (``WheelSpeedVx``)."""
    return WheelSpeedVx(vehicle).run(frame)


class BicycleKalmanFilter:
    """Linear bicycle-model Kalman filter for vy; ``step`` per sample, ``run`` over a frame (same numbers)."""

    def __init__(self, vehicle: Vehicle, tuning: KalmanTuning = KalmanTuning()):
        self.vehicle, self.tuning = vehicle, tuning
        self.vx_estimator = WheelSpeedVx(vehicle)
        self.Q = np.diag([tuning.q_vy ** 2, tuning.q_r ** 2])
        self.R = np.diag([tuning.sigma_r ** 2, tuning.sigma_ay ** 2])
        self.P0 = np.diag([tuning.p0_vy ** 2, tuning.p0_r ** 2])
        self.reset()

    def reset(self) -> None:
        self.x = np.zeros(2)  # [vy m/s, r rad/s]
        self.P = self.P0.copy()
        self._prev: tuple[float, float, float] | None = None  # t, u, delta of the previous sample

    def _discrete(self, u: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
        A, B = state_matrices(self.vehicle, u)
        M = np.zeros((3, 3))
        M[:2, :2], M[:2, 2:] = A, B
        E = _expm(M * dt)  # zero-order hold: [[A_d, B_d], [0, 1]]
        return E[:2, :2], E[:2, 2]

    def step(self, sample: Mapping[str, Any] | pd.Series) -> float:
        """Advance by one sample (contract columns) and return the vy estimate (m/s)."""
        tun = self.tuning
        t = _get(sample, "t")
        u = self.vx_estimator.step(sample)
        delta = _get(sample, "swa") / self.vehicle.steering_ratio
        z = np.array([_get(sample, "yaw_rate"), _get(sample, "ay")])
        prev, self._prev = self._prev, (t, u, delta)
        if u < tun.u_min or prev is None or prev[1] < tun.u_min:
            self.x = np.array([self.vehicle.cg_to_rear_m * z[0], z[0]])  # kinematic: zero rear slip
            self.P = self.P0.copy()
            return float(self.x[0])
        t0, u0, delta0 = prev
        Ad, Bd = self._discrete(u0, t - t0)  # predict over [t0, t] with the previous sample's input
        self.x = Ad @ self.x + Bd * delta0
        self.P = Ad @ self.P @ Ad.T + self.Q
        A, B = state_matrices(self.vehicle, u)
        C = np.array([[0.0, 1.0], [A[0, 0], A[0, 1] + u]])  # r; a_y = v_dot + u r
        D = np.array([0.0, B[0, 0]])
        innovation = z - (C @ self.x + D * delta)
        S = C @ self.P @ C.T + self.R
        K = np.linalg.solve(S, C @ self.P).T  # P C' S^-1 (S, P symmetric)
        self.x = self.x + K @ innovation
        IKC = np.eye(2) - K @ C
        self.P = IKC @ self.P @ IKC.T + K @ self.R @ K.T  # Joseph form
        return float(self.x[0])

    def run(self, frame: pd.DataFrame) -> np.ndarray:
        """vy (m/s) for every row of ``frame``, from a fresh filter."""
        self.reset()
        return np.array([self.step(row) for row in _rows(frame)])


def _expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of an 18-term Taylor series (error ~1e-16 at norm <= 0.5).

    For these 3x3 matrices it is about 100x faster than scipy.linalg.expm per call (tested equal).
    """
    s = max(0, int(np.ceil(np.log2(max(np.abs(M).sum(axis=1).max(), 1e-300) / 0.5))))
    X = M / 2.0 ** s
    E, term = np.eye(len(M)), np.eye(len(M))
    for k in range(1, 19):
        term = term @ X / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def _rows(frame: pd.DataFrame):
    cols = ["t", "swa", *OMEGA_COLUMNS, "ax", "ay", "yaw_rate"]
    data = frame[cols].to_numpy(dtype=float)
    for row in data:
        yield dict(zip(cols, row))


def kalman_vy(frame: pd.DataFrame, vehicle: Vehicle, tuning: KalmanTuning = KalmanTuning()) -> np.ndarray:
    """vy (m/s) per sample from the bicycle-model Kalman filter."""
    return BicycleKalmanFilter(vehicle, tuning).run(frame)


__all__ = [
    "AX_DEAD_BAND_MPS2",
    "BicycleKalmanFilter",
    "KalmanTuning",
    "WheelSpeedVx",
    "kalman_vy",
    "wheel_speed_vx",
]
