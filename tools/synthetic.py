"""Logged tests from a single-track (bicycle) model, eq. 4.4, for tests, benchmarks and quick studies.

Tire forces F_y = mu F_z tanh(C alpha / (mu F_z)) (linear, eq. 4.4, for small slip; saturating at mu F_z), slip
angles of eq. 4.3, cornering stiffness C = c_per_rad * F_z per axle. Output follows the logged-test contract:
t, swa, omega_*, ax, ay, yaw_rate, vx, vy (SI, 40 Hz), with optional Gaussian sensor noise.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from velheal.estimator.features import DT_S, G_MPS2, VehicleConstants

# Table 6.1 of the thesis.
THESIS_VEHICLES = {
    v.name: v for v in (
        VehicleConstants(1860, 2687, 0.40, 1.18, 1.77, 1.57, 20.05, "E-class"),
        VehicleConstants(1530, 2355, 0.33, 1.11, 1.67, 1.55, 17.41, "D-class"),
        VehicleConstants(2270, 4605, 0.34, 1.42, 1.44, 1.62, 17.40, "Chevrolet Equinox"),
        VehicleConstants(1830, 3234, 0.33, 1.40, 1.65, 1.60, 17.61, "C-class"),
        VehicleConstants(2444, 4183, 0.40, 1.45, 1.49, 1.75, 17.77, "Cadillac Escalade"),
        VehicleConstants(1413, 1537, 0.33, 1.01, 1.89, 1.67, 17.97, "C-class Hatchback"),
    )
}

MANEUVERS = ("step", "sine", "lane_change", "ramp", "slalom", "accel_turn")


def steering(kind: str, duration_s: float, amplitude_rad: float, freq_hz: float = 0.5) -> np.ndarray:
    """Steering-wheel angle (rad, shape (n,)) of a named manoeuvre at 40 Hz, starting straight."""
    t = np.arange(int(round(duration_s / DT_S))) * DT_S
    t1 = 1.0
    on = t >= t1
    if kind == "step" or kind == "accel_turn":
        return amplitude_rad * np.clip((t - t1) / 0.3, 0.0, 1.0)
    if kind == "sine":
        return amplitude_rad * np.sin(2 * np.pi * freq_hz * (t - t1)) * on
    if kind == "slalom":
        return amplitude_rad * np.sin(2 * np.pi * 2.0 * freq_hz * (t - t1)) * on
    if kind == "ramp":
        return amplitude_rad * np.clip((t - t1) / max(duration_s - t1, 1e-9), 0.0, 1.0)
    if kind == "lane_change":
        period = 1.0 / freq_hz
        s = np.sin(2 * np.pi * (t - t1) / period) * ((t >= t1) & (t < t1 + period))
        s2 = -np.sin(2 * np.pi * (t - t1 - 1.5 * period) / period) * ((t >= t1 + 1.5 * period) & (t < t1 + 2.5 * period))
        return amplitude_rad * (s + s2)
    raise ValueError(f"unknown manoeuvre {kind!r}; known: {', '.join(MANEUVERS)}")


def simulate(vehicle: VehicleConstants, swa: np.ndarray, u0_mps: float, ax_cmd_mps2: np.ndarray | None = None, *,
             mu: float = 1.0, c_per_rad: tuple[float, float] = (10.0, 11.5), noise: float = 0.0,
             seed: int = 0, substeps: int = 5) -> pd.DataFrame:
    """Integrate the bicycle model (RK4, ``substeps`` per 25 ms sample) under steering ``swa`` (rad, shape (n,))."""
    n = len(swa)
    ax_cmd = np.zeros(n) if ax_cmd_mps2 is None else np.asarray(ax_cmd_mps2, dtype=float)
    m, iz, a, b = vehicle.mass_kg, vehicle.yaw_inertia_kgm2, vehicle.cg_to_front_m, vehicle.cg_to_rear_m
    length = a + b
    fzf, fzr = m * G_MPS2 * b / length, m * G_MPS2 * a / length
    cf, cr = c_per_rad[0] * fzf, c_per_rad[1] * fzr

    def forces(v, r, u, delta):
        us = max(u, 0.5)
        af = delta - (v + a * r) / us  # eq. 4.3
        ar = (b * r - v) / us
        return mu * fzf * math.tanh(cf * af / (mu * fzf)), mu * fzr * math.tanh(cr * ar / (mu * fzr))

    def deriv(state, delta, axc):
        v, r, u = state
        fyf, fyr = forces(v, r, u, delta)
        vdot = (fyf * math.cos(delta) + fyr) / m - r * u  # eq. 4.2
        rdot = (a * fyf * math.cos(delta) - b * fyr) / iz
        return np.array([vdot, rdot, axc + v * r])

    out = np.zeros((n, 6))  # v, r, u, vdot, udot, delta
    state = np.array([0.0, 0.0, float(u0_mps)])
    h = DT_S / substeps
    for k in range(n):
        delta = swa[k] / vehicle.steering_ratio
        d0 = deriv(state, delta, ax_cmd[k])
        out[k] = [*state, d0[0], d0[2], delta]
        for _ in range(substeps):
            k1 = deriv(state, delta, ax_cmd[k])
            k2 = deriv(state + 0.5 * h * k1, delta, ax_cmd[k])
            k3 = deriv(state + 0.5 * h * k2, delta, ax_cmd[k])
            k4 = deriv(state + h * k3, delta, ax_cmd[k])
            state = state + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            state[2] = max(state[2], 0.5)
    v, r, u, vdot, udot, delta = out.T
    half = 0.5 * vehicle.track_m
    slip = 1.0 + np.clip(udot / (15.0 * G_MPS2), -0.05, 0.05)
    front_along = lambda lat: ((u + lat) * np.cos(delta) + (v + a * r) * np.sin(delta))
    df = pd.DataFrame({
        "t": np.arange(n) * DT_S,
        "swa": swa,
        "omega_fl": front_along(-r * half) * slip / vehicle.wheel_radius_m,
        "omega_fr": front_along(r * half) * slip / vehicle.wheel_radius_m,
        "omega_rl": (u - r * half) * slip / vehicle.wheel_radius_m,
        "omega_rr": (u + r * half) * slip / vehicle.wheel_radius_m,
        "ax": udot - v * r,  # eq. 4.1
        "ay": vdot + u * r,
        "yaw_rate": r,
        "vx": u,
        "vy": v,
    })
    if noise > 0:
        rng = np.random.default_rng(seed)
        scale = {"swa": 0.002, "ax": 0.05, "ay": 0.05, "yaw_rate": 0.002,
                 **{f"omega_{c}": 0.05 for c in ("fl", "fr", "rl", "rr")}}
        for col, s in scale.items():
            df[col] = df[col] + noise * s * rng.standard_normal(n)
    return df


def maneuver_library(vehicle: VehicleConstants, *, speeds_mps=(10.0, 20.0, 30.0), amplitudes_rad=(0.5, 1.5, 3.0),
                     kinds=MANEUVERS, mu: float = 1.0, duration_s: float = 8.0, noise: float = 0.0,
                     seed: int = 0) -> list[tuple[str, pd.DataFrame]]:
    """(name, log) for every manoeuvre x speed x amplitude; the steering scales with the vehicle's ratio/17."""
    logs = []
    rng = np.random.default_rng(seed)
    for kind in kinds:
        for u0 in speeds_mps:
            for amp in amplitudes_rad:
                sw_amp = amp * vehicle.steering_ratio / 17.0 * (10.0 / u0) ** 0.5
                swa = steering(kind, duration_s, sw_amp, freq_hz=float(rng.uniform(0.3, 0.7)))
                ax = np.where(np.arange(len(swa)) * DT_S > 1.0, 1.5, 0.0) if kind == "accel_turn" else None
                name = f"{vehicle.name}-{kind}-{u0:g}mps-{amp:g}rad"
                logs.append((name, simulate(vehicle, swa, u0, ax, mu=mu, noise=noise,
                                            seed=int(rng.integers(1 << 31)))))
    return logs


__all__ = ["MANEUVERS", "THESIS_VEHICLES", "maneuver_library", "simulate", "steering"]
