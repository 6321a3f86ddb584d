"""Fiala brush tire with combined slip, the numpy reference of the simulator's per-step kernel.

Pure lateral slip is the single-friction Fiala model (Pacejka 2012, Bobier & Gerdes 2013):

    F_y = -C_alpha tan(a) + C_alpha^2 / (3 mu F_z) |tan a| tan a - C_alpha^3 / (27 mu^2 F_z^2) tan^3 a,
    |a| < alpha_sl = atan(3 mu F_z / C_alpha);   F_y = -mu F_z sgn(a) beyond.

Combined slip uses the brush model's isotropic combination on normalised slips
``s_x = C_kappa kappa / (3 mu F_z)`` and ``s_y = C_alpha tan(alpha) / (3 mu F_z)``, ``s = |(s_x, s_y)|``:
the force magnitude is ``mu F_z (3 s - 3 s^2 + s^3)`` for ``s < 1`` (``mu F_z`` beyond), directed along the
slip. It reduces to the formula above for ``kappa = 0`` and to its longitudinal twin for ``alpha = 0``, and
``sqrt(F_x^2 + F_y^2) <= mu F_z`` holds by construction.

Low-speed treatment (the one place): slips divide by ``max(|v_x|, V_REG_MPS)``; below that speed the tire
behaves as a linear damper of rate C/V_REG_MPS instead of a singular slip (Chrono and the MuJoCo probe in
FIELD-NOTES use the same idea). Sign conventions: ISO-like, x forward, y left; ``alpha = atan(v_y / |v_x|)``
of the contact patch velocity, so a tire sliding left (alpha > 0) is pushed right (F_y < 0); slip ratio
``kappa = (R_e omega - v_x) / max(|v_x|, V_REG_MPS)``, positive when driving.
"""

from __future__ import annotations

import numpy as np

V_REG_MPS = 1.0  # low-speed regularisation of the slip denominators (m/s)


def alpha_sl(mu, fz, c_alpha):
    """Slip angle at which the Fiala lateral force saturates: atan(3 mu F_z / C_alpha) (rad)."""
    return np.arctan(3.0 * np.asarray(mu) * np.asarray(fz) / np.asarray(c_alpha))


def fiala_lateral(alpha, fz, mu, c_alpha):
    """Pure-slip Fiala lateral force F_y (N); arrays broadcast (shape of the broadcast)."""
    alpha, fz, mu, c_alpha = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (alpha, fz, mu, c_alpha)))
    ta = np.tan(alpha)
    cap = mu * fz
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(cap > 0, 1.0 / (3.0 * cap), 0.0)
        fy = -c_alpha * ta + c_alpha ** 2 * inv * np.abs(ta) * ta - c_alpha ** 3 * inv ** 2 / 3.0 * ta ** 3
    sliding = np.abs(alpha) >= alpha_sl(mu, fz, c_alpha)
    fy = np.where(sliding, -cap * np.sign(alpha), fy)
    return np.where(cap > 0, fy, 0.0)


def slips(vx, vy, omega, r_e):
    """Slip ratio kappa and slip angle alpha (rad) of a contact patch moving at (vx, vy), wheel spin omega."""
    den = np.maximum(np.abs(vx), V_REG_MPS)
    kappa = (r_e * np.asarray(omega) - vx) / den
    alpha = np.arctan2(vy, den)
    return kappa, alpha


def fiala_combined(kappa, alpha, fz, mu, c_kappa, c_alpha):
    """Combined-slip Fiala forces (F_x, F_y) in N, the tire frame; vectorised over any broadcast shape.

    kappa: slip ratio (-); alpha: slip angle (rad); fz: normal load (N, clipped at 0); mu: road friction.
    """
    kappa, alpha, fz, mu, c_kappa, c_alpha = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (kappa, alpha, fz, mu, c_kappa, c_alpha)))
    fz = np.maximum(fz, 0.0)
    cap = mu * fz
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(cap > 0, 1.0 / (3.0 * cap), 0.0)
        sx = c_kappa * kappa * inv
        sy = c_alpha * np.tan(alpha) * inv
        s = np.hypot(sx, sy)
        sc = np.minimum(s, 1.0)
        mag = cap * (3.0 * sc - 3.0 * sc ** 2 + sc ** 3)
        scale = np.where(s > 0, mag / s, 0.0)
    # below the normalisation the tire is linear: F = C * slip exactly at s -> 0
    fx = np.where(cap > 0, scale * sx, 0.0)
    fy = np.where(cap > 0, -scale * sy, 0.0)
    return fx, fy


__all__ = ["V_REG_MPS", "alpha_sl", "fiala_combined", "fiala_lateral", "slips"]
