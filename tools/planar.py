"""An independent planar two-track vehicle model with Fiala tires, integrated with scipy's solve_ivp.

It checks the MuJoCo simulator (sim/) from outside: same vehicle parameters, same tire law, none of its code.

States: body-frame velocities vx, vy at the CG (m/s) and yaw rate r (rad/s). Per wheel i (FL, FR, RL, RR at
(x_i, y_i) from the CG, ``Vehicle.corner_positions_m``), with road-wheel angles (delta, delta, 0, 0):

    contact-patch velocity     (vx - r y_i, vy + r x_i), rotated into the wheel frame by -delta_i
    slip angle                 alpha_i = atan2(v_lat, max(|v_long|, V_REG_MPS))   (models.tire.slips)
    lateral force (wheel)      F_y,i = tire.fiala_lateral(alpha_i, F_z,i, mu, C_alpha,i),
                               C_alpha,i = cornering_stiffness(F_z,static,i, Fz0) (constant, static load)
    normal load (quasi-static) F_z,i = F_z,static,i -+ m a_x h / (2 L) -+ chi_axle m a_y h / T
                               (front loses under +a_x; the left wheels lose under +a_y; chi_front =
                               roll_stiffness_front_share, chi_rear = 1 - chi_front; clipped at 0)
    body equations             m (vx_dot - vy r) = sum F_x,i + F_hold,  m (vy_dot + vx r) = sum F_y,i,
                               I_z r_dot = sum (x_i F_y,i - y_i F_x,i)

a_x, a_y (accelerometer at the CG) depend on the loads and the loads on them: the quasi-static loads are the
fixed point, iterated to 1e-9 m/s^2 in every right-hand side. ``hold_speed=True`` adds the ideal force F_hold at
the CG that keeps vx_dot = 0 (no yaw moment, no tire capacity used); ``False`` coasts with no longitudinal force.

Differences from the MuJoCo simulator (by design, so that agreement means something):
* no suspension, roll or pitch dynamics: load transfer is instantaneous (the MuJoCo car's roll and pitch modes
  lag it by their own dynamics) and the whole mass sits at the CG height (no unsprung-mass split);
* no wheel spin dynamics and no combined slip: the wheels roll freely (pure lateral Fiala), the speed is held
  by a force at the CG instead of drive/brake torques tracked by a PID;
* cornering stiffness fixed at each wheel's static load (only mu F_z follows the load);
* no tire vertical compliance, no relaxation length, no drag or rolling resistance, parallel steering (no
  Ackermann, no steering compliance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.integrate import solve_ivp

from velheal.models.tire import fiala_lateral, slips
from velheal.models.vehicle import Vehicle, cornering_stiffness

LOAD_ITER_TOL = 1e-9  # m/s^2, quasi-static load fixed point
LOAD_ITER_MAX = 50
WHEEL_NAMES = ("fl", "fr", "rl", "rr")


@dataclass(frozen=True)
class PlanarParams:
    """Two-track parameters (SI): mass, yaw inertia, CG height, track, a, b, steering ratio, R_e, roll share,
    and per wheel (FL, FR, RL, RR) positions x, y (m), static loads (N) and cornering stiffnesses (N/rad)."""

    m: float
    iz: float
    h: float
    track: float
    a: float
    b: float
    steering_ratio: float
    r_e: float
    roll_share_front: float
    x: tuple[float, float, float, float]
    y: tuple[float, float, float, float]
    fz_static: tuple[float, float, float, float]
    c_alpha: tuple[float, float, float, float]

    @classmethod
    def of(cls, vehicle: Vehicle) -> PlanarParams:
        fz_f, fz_r = vehicle.static_wheel_load_n
        fz = (fz_f, fz_f, fz_r, fz_r)
        pos = vehicle.corner_positions_m
        return cls(m=vehicle.mass_kg, iz=vehicle.yaw_inertia_kgm2, h=vehicle.cg_height_m, track=vehicle.track_m,
                   a=vehicle.cg_to_front_m, b=vehicle.cg_to_rear_m, steering_ratio=vehicle.steering_ratio,
                   r_e=vehicle.wheel_radius_m, roll_share_front=vehicle.roll_stiffness_front_share,
                   x=tuple(p[0] for p in pos), y=tuple(p[1] for p in pos), fz_static=fz,
                   c_alpha=tuple(float(cornering_stiffness(f, vehicle.tire_nominal_load_n)) for f in fz))


class _Model:
    """Right-hand side and outputs of the two-track model for one (vehicle, mu, hold_speed)."""

    def __init__(self, p: PlanarParams, mu: float, hold_speed: bool):
        self.p, self.mu, self.hold = p, float(mu), bool(hold_speed)
        self.x, self.y = np.array(p.x), np.array(p.y)
        self.fz0, self.c = np.array(p.fz_static), np.array(p.c_alpha)
        L = p.a + p.b
        self.k_ax = p.m * p.h / (2.0 * L) * np.array([1.0, 1.0, -1.0, -1.0])  # F_z change per unit a_x (loss > 0)
        chi = np.array([p.roll_share_front, p.roll_share_front, 1 - p.roll_share_front, 1 - p.roll_share_front])
        self.k_ay = chi * p.m * p.h / p.track * np.array([1.0, -1.0, 1.0, -1.0])  # per unit a_y (left loses)
        self.ay_last = 0.0  # start of the next load iteration (changes results only below LOAD_ITER_TOL)

    def wheel_kinematics(self, vx, vy, r, delta):
        """Wheel-frame contact-patch velocities (v_long, v_lat) and steer angles of the four wheels."""
        d = np.array([delta, delta, 0.0, 0.0])
        vpx, vpy = vx - r * self.y, vy + r * self.x
        cd, sd = np.cos(d), np.sin(d)
        return cd * vpx + sd * vpy, -sd * vpx + cd * vpy, cd, sd

    def forces(self, vx, vy, r, delta):
        """Body forces and accelerometer: (sum F_x, sum F_y, M_z, a_x, a_y, F_z) at the quasi-static loads."""
        v_long, v_lat, cd, sd = self.wheel_kinematics(vx, vy, r, delta)
        _, alpha = slips(v_long, v_lat, v_long / self.p.r_e, self.p.r_e)
        m = self.p.m
        ax = -vy * r if self.hold else 0.0  # u_dot = 0 with the ideal holding force

        def evaluate(ay_guess):
            fz = np.maximum(self.fz0 - self.k_ax * ax - self.k_ay * ay_guess, 0.0)
            fy_w = fiala_lateral(alpha, fz, self.mu, self.c)  # wheel frame
            fx_b, fy_b = -sd * fy_w, cd * fy_w
            return fz, fx_b, fy_b, float(fy_b.sum()) / m - ay_guess

        # the loads' fixed point a_y = sum F_y(F_z(a_y)) / m by the secant method from the last solution
        ay0, ay1 = self.ay_last, self.ay_last + 0.01
        g0 = evaluate(ay0)[3]
        for _ in range(LOAD_ITER_MAX):
            fz, fx_b, fy_b, g1 = evaluate(ay1)
            ax_new = ax if self.hold else float(fx_b.sum()) / m  # coasting: a_x from the tire forces too
            if abs(g1) < LOAD_ITER_TOL and abs(ax_new - ax) < LOAD_ITER_TOL:
                break
            ax = ax_new
            ay0, ay1, g0 = ay1, ay1 - g1 * (ay1 - ay0) / (g1 - g0) if g1 != g0 else ay1 + g1, g1
        ay = ay1
        self.ay_last = ay
        sum_fx, sum_fy = float(fx_b.sum()), float(fy_b.sum())
        mz = float(np.sum(self.x * fy_b - self.y * fx_b))
        return sum_fx, sum_fy, mz, ax, ay, fz

    def rhs(self, vx, vy, r, delta):
        _, _sum_fy, mz, ax, ay, _ = self.forces(vx, vy, r, delta)
        vx_dot = ax + vy * r  # = 0 when holding speed
        return np.array([vx_dot, ay - vx * r, mz / self.p.iz]), ax, ay


def simulate_planar(vehicle: Vehicle, t_s, swa_rad, mu: float, vx0_mps: float, hold_speed: bool = True,
                    vy0_mps: float = 0.0, r0_radps: float = 0.0) -> pd.DataFrame:
    """Simulate the two-track model on the steering-wheel angle ``swa_rad`` (rad) sampled at ``t_s`` (s).

    swa is interpolated linearly between samples; road-wheel angle = swa / steering_ratio on both front wheels.
    Integrated with RK45, rtol 1e-6, atol 1e-9, max step the smallest sample interval.

    Returns a DataFrame at the times ``t_s`` with columns t, vx, vy (m/s), yaw_rate (rad/s), ay, ax (m/s^2,
    accelerometer at the CG), beta (rad, atan2(vy, vx)), then swa, delta (rad) and the free-rolling wheel spins
    omega_fl, omega_fr, omega_rl, omega_rr (rad/s: wheel-frame contact-patch speed / R_e).
    """
    t_s = np.asarray(t_s, dtype=float)
    swa = np.asarray(swa_rad, dtype=float)
    if t_s.ndim != 1 or t_s.shape != swa.shape or t_s.size < 2 or np.any(np.diff(t_s) <= 0):
        raise ValueError("t_s must be increasing and swa_rad the same length (>= 2 samples)")
    if not (mu > 0 and vx0_mps > 0):
        raise ValueError(f"need mu > 0 and vx0 > 0, got mu={mu}, vx0={vx0_mps}")
    p = PlanarParams.of(vehicle)
    model = _Model(p, mu, hold_speed)

    def delta_at(t):
        return float(np.interp(t, t_s, swa)) / p.steering_ratio

    sol = solve_ivp(lambda t, y: model.rhs(y[0], y[1], y[2], delta_at(t))[0], (t_s[0], t_s[-1]),
                    [vx0_mps, vy0_mps, r0_radps], method="RK45", t_eval=t_s, rtol=1e-6, atol=1e-9,
                    max_step=float(np.min(np.diff(t_s))))
    if not sol.success:
        raise RuntimeError(f"planar model integration failed: {sol.message}")
    vx, vy, r = sol.y
    n = t_s.size
    ax, ay = np.empty(n), np.empty(n)
    omega = np.empty((4, n))
    delta = swa / p.steering_ratio
    for k in range(n):
        _, ax[k], ay[k] = model.rhs(vx[k], vy[k], r[k], delta[k])
        omega[:, k] = model.wheel_kinematics(vx[k], vy[k], r[k], delta[k])[0] / p.r_e
    out = {"t": t_s, "vx": vx, "vy": vy, "yaw_rate": r, "ay": ay, "ax": ax, "beta": np.arctan2(vy, vx),
           "swa": swa, "delta": delta}
    out.update({f"omega_{w}": omega[i] for i, w in enumerate(WHEEL_NAMES)})
    return pd.DataFrame(out)


def wheel_loads(vehicle: Vehicle, vx: float, vy: float, r: float, delta: float, mu: float,
                hold_speed: bool = True) -> np.ndarray:
    """Quasi-static normal loads F_z (N) of FL, FR, RL, RR in the state (vx, vy, r) at road-wheel angle delta."""
    return _Model(PlanarParams.of(vehicle), mu, hold_speed).forces(vx, vy, r, delta)[5]


__all__ = ["PlanarParams", "simulate_planar", "wheel_loads"]
