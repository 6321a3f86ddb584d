"""The Bobier–Gerdes stability envelope in the beta–r phase plane (thesis section 6.4.1, eq. 6.1-6.3).

Per (vehicle, vx, mu) the envelope used by the thesis (the red parallelogram of fig. 6.22) is bounded by

* the steady-state yaw-rate bounds ``r = +-mu g / vx`` (eq. 6.1), and
* the rear-slip bounds ``beta = b r / vx +- tan(alpha_sl,r)`` (eq. 6.2), with the REAR axle's peak slip
  angle ``alpha_sl,r = atan(3 mu F_zr / C_alpha,r)`` (F_zr static rear axle load, C_alpha,r rear axle
  cornering stiffness). Eq. 6.2 in the thesis prints the front symbol; the bound is the rear axle's.

``beta`` is the sideslip angle atan(vy / vx) in rad. Eq. 6.2 is the small-angle form of |alpha_r| <= alpha_sl,r
with alpha_r = beta - b r / vx (exact in tan(beta) = vy / vx); it is used as printed.

The front-slip lines of eq. 6.3 (black in fig. 6.22, not part of the envelope) are provided for plots.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vehicle import G, Vehicle


@dataclass(frozen=True)
class Envelope:
    """The envelope of one (vehicle, vx, mu): vx (m/s), mu, a and b (m), r_max (rad/s), peak slip angles (rad)."""

    vx: float
    mu: float
    a: float
    b: float
    r_max: float  # eq. 6.1
    alpha_sl_r: float  # rear axle, eq. 6.2
    alpha_sl_f: float  # front axle, eq. 6.3 (plots only)

    @property
    def tan_alpha_sl_r(self) -> float:
        return float(np.tan(self.alpha_sl_r))

    def beta_bounds(self, r) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper rear-slip bound on beta (rad) at yaw rate r (rad/s), eq. 6.2."""
        centre = self.b * np.asarray(r, dtype=float) / self.vx
        return centre - self.tan_alpha_sl_r, centre + self.tan_alpha_sl_r


def envelope(vehicle: Vehicle, vx: float, mu: float) -> Envelope:
    """The Bobier–Gerdes envelope at speed vx (m/s, > 0) and road friction mu (> 0)."""
    vx, mu = float(vx), float(mu)
    if not vx > 0:
        raise ValueError(f"the envelope needs a positive speed vx, got {vx}")
    if not mu > 0:
        raise ValueError(f"the envelope needs a positive friction mu, got {mu}")
    fz_f, fz_r = (2.0 * f for f in vehicle.static_wheel_load_n)  # axle loads (N)
    c_f, c_r = vehicle.axle_cornering_stiffness  # axle stiffnesses (N/rad)
    return Envelope(vx=vx, mu=mu, a=vehicle.cg_to_front_m, b=vehicle.cg_to_rear_m,
                    r_max=mu * G / vx,  # eq. 6.1
                    alpha_sl_r=float(np.arctan(3.0 * mu * fz_r / c_r)),  # eq. 6.2, rear axle
                    alpha_sl_f=float(np.arctan(3.0 * mu * fz_f / c_f)))


def exceedance(env: Envelope, beta, r) -> np.ndarray:
    """How far (beta, r) lies outside the envelope, normalised; 0 inside or on the boundary.

    max(0, |r| / r_max - 1, |beta - b r / vx| / tan(alpha_sl,r) - 1): the distance beyond the violated bound in
    units of that band's half-width (0.2 = 20 % past the yaw-rate or rear-slip limit). Vectorised.
    """
    beta, r = np.asarray(beta, dtype=float), np.asarray(r, dtype=float)
    over_r = np.abs(r) / env.r_max - 1.0  # eq. 6.1
    over_beta = np.abs(beta - env.b * r / env.vx) / env.tan_alpha_sl_r - 1.0  # eq. 6.2
    return np.maximum(0.0, np.maximum(over_r, over_beta))


def inside(env: Envelope, beta, r) -> np.ndarray:
    """True where (beta, r) lies inside the envelope or on its boundary. Vectorised."""
    return exceedance(env, beta, r) <= 0.0


def boundary(env: Envelope) -> tuple[np.ndarray, np.ndarray]:
    """The closed envelope polygon (beta, r) in rad and rad/s: 5 points, the first repeated (fig. 6.22 red)."""
    t = env.tan_alpha_sl_r
    r = np.array([env.r_max, env.r_max, -env.r_max, -env.r_max, env.r_max])
    beta = env.b * r / env.vx + np.array([-t, t, t, -t, -t])
    return beta, r


def lines(env: Envelope, delta: float = 0.0, r_extent: float | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """End points (beta, r) of the phase-plane lines of fig. 6.22, each over r in +-r_extent (default 1.5 r_max).

    Keys: ``r_max``, ``r_min`` (eq. 6.1, horizontal, over the beta span of the envelope widened by half),
    ``rear_max``, ``rear_min`` (eq. 6.2), ``front_max``, ``front_min`` (eq. 6.3 at road-wheel angle delta, rad).
    """
    ext = 1.5 * env.r_max if r_extent is None else float(r_extent)
    r = np.array([-ext, ext])
    t_r = env.tan_alpha_sl_r
    beta_edge, _ = boundary(env)
    half = 0.5 * (beta_edge.max() - beta_edge.min())
    b_span = np.array([beta_edge.min() - half, beta_edge.max() + half])
    return {
        "r_max": (b_span, np.full(2, env.r_max)),
        "r_min": (b_span, np.full(2, -env.r_max)),
        "rear_max": (env.b * r / env.vx + t_r, r),  # eq. 6.2
        "rear_min": (env.b * r / env.vx - t_r, r),
        "front_max": (-env.a * r / env.vx + np.tan(env.alpha_sl_f + delta), r),  # eq. 6.3
        "front_min": (-env.a * r / env.vx + np.tan(-env.alpha_sl_f + delta), r),
    }


__all__ = ["Envelope", "boundary", "envelope", "exceedance", "inside", "lines"]
