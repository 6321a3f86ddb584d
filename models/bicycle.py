"""The linear single-track (bicycle) model of the thesis, eq. 4.2-4.4, as pure vectorised functions.

State ``[v, r]`` (lateral velocity at the CG, m/s; yaw rate, rad/s), input ``delta`` (front road-wheel angle,
rad), parameter ``u`` (longitudinal speed, m/s). Axle cornering stiffnesses ``C_alpha_f``, ``C_alpha_r`` (N/rad,
two tires each) come from ``Vehicle.axle_cornering_stiffness`` unless a ``BicycleParams`` is passed instead.

Sign convention (thesis, eq. 4.3): slip angles are positive when the axle force is positive (to the left),
``F_y = C_alpha * alpha``. ``models.tire`` uses the ISO-like opposite convention (``alpha_tire = -alpha``,
``F_y = -C_alpha tan(alpha_tire)``); the forces agree.

Every function broadcasts over array arguments (samples); matrices carry the broadcast shape in front:
``A.shape == shape + (2, 2)``, ``B.shape == shape + (2, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vehicle import Vehicle


@dataclass(frozen=True)
class BicycleParams:
    """Single-track parameters: m (kg), I_z (kg m^2), a, b (m), axle cornering stiffnesses c_f, c_r (N/rad)."""

    m: float
    iz: float
    a: float
    b: float
    c_f: float
    c_r: float

    def __post_init__(self) -> None:
        for k in ("m", "iz", "a", "b", "c_f", "c_r"):
            if not getattr(self, k) > 0:
                raise ValueError(f"bicycle parameter {k} must be positive, got {getattr(self, k)}")

    @property
    def wheelbase(self) -> float:
        return self.a + self.b

    @property
    def k_us(self) -> float:
        """Understeer gradient K_us = m/L (b/C_f - a/C_r), rad per m/s^2."""
        return self.m / self.wheelbase * (self.b / self.c_f - self.a / self.c_r)

    @classmethod
    def of(cls, vehicle: Vehicle | BicycleParams) -> BicycleParams:
        if isinstance(vehicle, BicycleParams):
            return vehicle
        c_f, c_r = vehicle.axle_cornering_stiffness
        return cls(m=vehicle.mass_kg, iz=vehicle.yaw_inertia_kgm2, a=vehicle.cg_to_front_m,
                   b=vehicle.cg_to_rear_m, c_f=c_f, c_r=c_r)


def _speed(u) -> np.ndarray:
    u = np.asarray(u, dtype=float)
    if np.any(u <= 0):
        raise ValueError("the linear bicycle model needs a positive speed u (it divides by u)")
    return u


def state_matrices(vehicle: Vehicle | BicycleParams, u) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of eq. 4.4: ``[v_dot, r_dot] = A [v, r] + B delta`` at speed ``u`` (m/s)."""
    p = BicycleParams.of(vehicle)
    u = _speed(u)
    m, iz, a, b, c_f, c_r = p.m, p.iz, p.a, p.b, p.c_f, p.c_r
    A = np.empty(u.shape + (2, 2))
    A[..., 0, 0] = -(c_f + c_r) / (u * m)
    A[..., 0, 1] = -(u + (a * c_f - b * c_r) / (u * m))
    A[..., 1, 0] = -(a * c_f - b * c_r) / (u * iz)
    A[..., 1, 1] = -(a * a * c_f + b * b * c_r) / (u * iz)
    B = np.empty(u.shape + (2, 1))
    B[..., 0, 0] = c_f / m
    B[..., 1, 0] = a * c_f / iz
    return A, B


def steady_state_yaw_gain(vehicle: Vehicle | BicycleParams, u) -> np.ndarray:
    """Steady-state yaw-rate gain r/delta = u / (L + K_us u^2) (1/s)."""
    p = BicycleParams.of(vehicle)
    u = _speed(u)
    return u / (p.wheelbase + p.k_us * u * u)


def steady_state_vy(vehicle: Vehicle | BicycleParams, u, delta) -> np.ndarray:
    """Steady-state lateral velocity v (m/s) for road-wheel angle ``delta`` (rad): zero of eq. 4.4.

    From the rear axle: alpha_r = (b r - v)/u = m a u r / (L C_r), so v = r (b - m a u^2 / (L C_r)).
    """
    p = BicycleParams.of(vehicle)
    u = _speed(u)
    r = steady_state_yaw_gain(p, u) * np.asarray(delta, dtype=float)
    return r * (p.b - p.m * p.a * u * u / (p.wheelbase * p.c_r))


def slip_angles(vehicle: Vehicle | BicycleParams, u, v, r, delta) -> tuple[np.ndarray, np.ndarray]:
    """Axle slip angles (alpha_f, alpha_r) in rad of eq. 4.3 (small-angle form, thesis sign)."""
    p = BicycleParams.of(vehicle)
    u = _speed(u)
    v, r, delta = (np.asarray(x, dtype=float) for x in (v, r, delta))
    alpha_f = delta - (v + p.a * r) / u  # eq. 4.3
    alpha_r = (p.b * r - v) / u
    return alpha_f, alpha_r


def derivatives(vehicle: Vehicle | BicycleParams, u, v, r, delta) -> tuple[np.ndarray, np.ndarray]:
    """(v_dot, r_dot) of eq. 4.2 with linear axle forces F_y = C_alpha alpha (eq. 4.4 written out)."""
    p = BicycleParams.of(vehicle)
    alpha_f, alpha_r = slip_angles(p, u, v, r, delta)
    f_yf, f_yr = p.c_f * alpha_f, p.c_r * alpha_r
    v_dot = (f_yf + f_yr) / p.m - np.asarray(u, dtype=float) * np.asarray(r, dtype=float)
    r_dot = (p.a * f_yf - p.b * f_yr) / p.iz
    return v_dot, r_dot


def lateral_acceleration(vehicle: Vehicle | BicycleParams, u, v, r, delta) -> np.ndarray:
    """Accelerometer a_y = v_dot + u r = (F_yf + F_yr) / m (m/s^2)."""
    p = BicycleParams.of(vehicle)
    alpha_f, alpha_r = slip_angles(p, u, v, r, delta)
    return (p.c_f * alpha_f + p.c_r * alpha_r) / p.m


__all__ = [
    "BicycleParams",
    "derivatives",
    "lateral_acceleration",
    "slip_angles",
    "state_matrices",
    "steady_state_vy",
    "steady_state_yaw_gain",
]
