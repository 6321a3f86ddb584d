"""Fiala brush tire with combined slip, the numpy reference of the simulator's per-step kernel.

Pure lateral slip is the single-friction Fiala model (Pacejka 2012, Bobier & Gerdes 2013):

    F_y = -C_alpha tan(a) + C_alpha^2 / (3 mu F_z) |tan a| tan a - C_alpha^3 / (27 mu^2 F_z^2) tan^3 a,
    |a| < alpha_sl = atan(3 mu F_z / C_alpha);   F_y = -mu F_z sgn(a) beyond.

Combined slip uses the brush model's isotropic combination on normalised slips
``s_x = C_kappa kappa / (3 mu F_z)`` and ``s_y = C_alpha tan(alpha) / (3 mu F_z)``, ``s = |(s_x, s_y)|``:
the force magnitude is ``mu F_z (3 s - 3 s^2 + s^3)`` for ``s < 1`` (``mu F_z`` beyond), directed along the
slip. It reduces to the formula above for ``kappa = 0`` and to its longitudinal twin for ``alpha = 0``, and
``sqrt(F_x^2 + F_y^2) <= mu F_z`` holds by construction.

Coupling (the ``combined_slip_coupling`` key, c in [0, 1.5]): below the limit the isotropic combination takes
as much lateral stiffness from a braking or driving tire as its share of the friction used (a front tire
braking at 44 % of it loses 17 % of its cornering stiffness), where a Magic-Formula tire's combined-slip
weighting ``G_yk = cos(C_yk atan(B_yk kappa))`` loses 0.4 % at the same slip (CommonRoad's tire, kappa 0.012).
With c < 1 each direction's curve is taken at ``|(s_x, c s_y)|`` (longitudinal) or ``|(c s_x, s_y)|``
(lateral), each force along its own slip, and the pair scaled back onto the friction circle where it leaves
it: c = 1 is the combination above, c = 0 two independent pure-slip curves held to the circle. Pure slip is
the same curve for every c.

Shape (the ``fiala_shape`` key, n): the magnitude is ``mu F_z (1 - (1 - s)^n)`` with ``s`` normalised by
``n mu F_z`` instead of ``3 mu F_z``; n = 3 is Fiala's curve exactly (``3 s - 3 s^2 + s^3 = 1 - (1 - s)^3``).
Every n keeps the slope C at the origin, reaches ``mu F_z`` at ``s = 1`` with zero slope (C1), and rises
monotonically; its small-slip droop ``F = C a - (n - 1) / (2 n) C^2 a^2 / (mu F_z) + ...`` shrinks as n
falls, so n of 1.5-2 comes within 5 % of a Magic-Formula tire (C = 1.3, same stiffness and friction) at
1-3 deg of slip where Fiala's n = 3 gives 7-9 % less.

Load sensitivity of friction (the ``friction_load_sensitivity`` key, k): a tire's friction falls as its load
rises above static, ``mu_tire = mu (1 - k (F_z / F_z,static - 1))``, clipped to ``[0.1 mu, (1 + k) mu]``
(the linear term of Pacejka's ``mu_y = PDY1 + PDY2 dfz``, k = -PDY2 / PDY1, about its static load).

Low-speed treatment (the one place): slips divide by ``max(|v_x|, V_REG_MPS)``; below that speed the tire
behaves as a linear damper of rate C/V_REG_MPS instead of a singular slip (Chrono and the MuJoCo probe in
FIELD-NOTES use the same idea). Sign conventions: ISO-like, x forward, y left; ``alpha = atan(v_y / |v_x|)``
of the contact patch velocity, so a tire sliding left (alpha > 0) is pushed right (F_y < 0); slip ratio
``kappa = (R_e omega - v_x) / max(|v_x|, V_REG_MPS)``, positive when driving.
"""

from __future__ import annotations

import numpy as np

V_REG_MPS = 1.0  # low-speed regularisation of the slip denominators (m/s)
FIALA_SHAPE = 3.0  # n of Fiala's own curve


def alpha_sl(mu, fz, c_alpha, shape=FIALA_SHAPE):
    """Slip angle at which the lateral force saturates: atan(n mu F_z / C_alpha) (rad); n = 3 for Fiala."""
    return np.arctan(shape * np.asarray(mu) * np.asarray(fz) / np.asarray(c_alpha))


def brush_magnitude(s, shape=FIALA_SHAPE):
    """Force over the friction limit mu F_z at normalised slip ``s`` >= 0: 1 - (1 - min(s, 1))^n."""
    return 1.0 - (1.0 - np.minimum(s, 1.0)) ** shape


def load_sensitive_mu(mu, fz, fz_static, sensitivity):
    """Friction of a tire at load ``fz`` (N) whose friction is ``mu`` at ``fz_static``: see the module text."""
    k = np.asarray(sensitivity, dtype=float)
    out = np.asarray(mu) * (1.0 - k * (np.asarray(fz) / np.asarray(fz_static) - 1.0))
    return np.clip(out, 0.1 * np.asarray(mu), (1.0 + k) * np.asarray(mu))


def fiala_lateral(alpha, fz, mu, c_alpha, shape=FIALA_SHAPE):
    """Pure-slip lateral force F_y (N) of the brush curve of shape n (Fiala's for n = 3); arrays broadcast."""
    alpha, fz, mu, c_alpha = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (alpha, fz, mu, c_alpha)))
    ta = np.tan(alpha)
    cap = mu * fz
    with np.errstate(divide="ignore", invalid="ignore"):
        if shape == FIALA_SHAPE:
            inv = np.where(cap > 0, 1.0 / (3.0 * cap), 0.0)
            fy = -c_alpha * ta + c_alpha ** 2 * inv * np.abs(ta) * ta - c_alpha ** 3 * inv ** 2 / 3.0 * ta ** 3
        else:
            s = np.where(cap > 0, c_alpha * np.abs(ta) / (shape * cap), 0.0)
            fy = -np.sign(ta) * cap * brush_magnitude(s, shape)
    sliding = np.abs(alpha) >= alpha_sl(mu, fz, c_alpha, shape)
    fy = np.where(sliding, -cap * np.sign(alpha), fy)
    return np.where(cap > 0, fy, 0.0)


def slips(vx, vy, omega, r_e):
    """Slip ratio kappa and slip angle alpha (rad) of a contact patch moving at (vx, vy), wheel spin omega."""
    den = np.maximum(np.abs(vx), V_REG_MPS)
    kappa = (r_e * np.asarray(omega) - vx) / den
    alpha = np.arctan2(vy, den)
    return kappa, alpha


def fiala_combined(kappa, alpha, fz, mu, c_kappa, c_alpha, shape=FIALA_SHAPE, coupling=1.0):
    """Combined-slip brush forces (F_x, F_y) in N, the tire frame; vectorised over any broadcast shape.

    kappa: slip ratio (-); alpha: slip angle (rad); fz: normal load (N, clipped at 0); mu: road friction;
    shape: n of the brush curve (3: Fiala); coupling: c of the module text (1: the isotropic combination).
    """
    cap, sx, sy = _normalised_slips(kappa, alpha, fz, mu, c_kappa, c_alpha, shape)
    if coupling != 1.0:
        return _coupled(cap, sx, sy, shape, coupling)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.hypot(sx, sy)
        sc = np.minimum(s, 1.0)
        if shape == FIALA_SHAPE:
            mag = cap * (3.0 * sc - 3.0 * sc ** 2 + sc ** 3)
        else:
            mag = cap * brush_magnitude(s, shape)
        scale = np.where(s > 0, mag / s, 0.0)
    # below the normalisation the tire is linear: F = C * slip exactly at s -> 0
    fx = np.where(cap > 0, scale * sx, 0.0)
    fy = np.where(cap > 0, -scale * sy, 0.0)
    return fx, fy


def _normalised_slips(kappa, alpha, fz, mu, c_kappa, c_alpha, shape):
    """The friction limit mu F_z (F_z clipped at 0) and the normalised slips s_x, s_y of the module text, each
    of the inputs' broadcast shape (0 where the tire carries no load)."""
    kappa, alpha, fz, mu, c_kappa, c_alpha = np.broadcast_arrays(
        *(np.asarray(x, dtype=float) for x in (kappa, alpha, fz, mu, c_kappa, c_alpha)))
    cap = mu * np.maximum(fz, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(cap > 0, 1.0 / (shape * cap), 0.0)
    return cap, c_kappa * kappa * inv, c_alpha * np.tan(alpha) * inv


def _coupled(cap, sx, sy, shape, coupling):
    """:func:`fiala_combined` for a coupling c other than 1: F_x from the curve at s_lon = |(s_x, c s_y)|, F_y at
    s_lat = |(c s_x, s_y)|, each along its own slip, the pair scaled back onto the friction circle."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s_lon, s_lat = np.hypot(sx, coupling * sy), np.hypot(coupling * sx, sy)
        fx = np.where(s_lon > 0, cap * brush_magnitude(s_lon, shape) / s_lon * sx, 0.0)
        fy = np.where(s_lat > 0, -cap * brush_magnitude(s_lat, shape) / s_lat * sy, 0.0)
        f = np.hypot(fx, fy)
        k = np.where(f > cap, cap / f, 1.0)
    return np.where(cap > 0, fx * k, 0.0), np.where(cap > 0, fy * k, 0.0)


__all__ = ["FIALA_SHAPE", "V_REG_MPS", "alpha_sl", "brush_magnitude", "fiala_combined",
           "fiala_lateral", "load_sensitive_mu", "slips"]
