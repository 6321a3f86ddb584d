"""Steady states, the steering limit and the phase-plane nullclines of the nonlinear bicycle model (casadi).

The model is eq. 4.2 at constant speed u = vx with Fiala axle forces (one friction mu, models.tire):

    m (v_dot + u r) = F_yf(alpha_f) cos(delta) + F_yr(alpha_r)
    I_z r_dot       = a F_yf(alpha_f) cos(delta) - b F_yr(alpha_r)
    alpha_f = delta - atan((v + a r) / u),   alpha_r = atan((b r - v) / u)        (eq. 4.3, exact kinematics)

in the thesis sign (force along +alpha). F_xf = 0: the force that holds the speed is ideal and acts without a
lateral component or yaw moment, and takes no tire capacity. Axle loads are static, or with
``load_transfer=True`` shifted by the quasi-static longitudinal transfer m a_x h / L with the accelerometer
a_x = u_dot - v r = -v r of constant-speed motion. Cornering stiffnesses stay at their static-load values
(``Vehicle.axle_cornering_stiffness``); the friction limit mu F_z follows the load.

The Fiala force is written as the cubic of models.tire evaluated at tan(alpha) clipped to +-tan(alpha_sl). The
cubic's slope is zero at the clip, so this expression equals ``tire.fiala_lateral`` exactly and is C1 in alpha
(only its second derivative jumps at alpha_sl); casadi's Newton solver needs no further smoothing.

The steering limit is the road-wheel angle at which the steady-state branch that starts at delta = 0 either has
an axle reach alpha_sl or folds (a saddle-node: det of the Jacobian of (v_dot, r_dot) zero), whichever comes
first. If the rear axle saturates first, that is a saddle-node too (no steady state beyond it); with load
transfer a fold can come before alpha_sl (at low speed v > 0, a_x = -v r < 0 unloads the rear). If the front
saturates first (every static-load case: the front carries F_yf = m a_y b / (L cos delta)
against the rear's m a_y a / L at equal utilisation), steady states go on existing beyond it, but a_y no longer
grows: it falls as mu g cos(delta); the limit is then the onset of that plateau, whose a_y the largest steady
a_y exceeds by less than 1e-3 relative (tested).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .vehicle import G, Vehicle

DELTA_STEP_RAD = 0.001  # continuation step along the steady-state branch (at least; see _step)
DELTA_MAX_RAD = 1.0  # no road wheel steers further: a friction limit beyond it does not exist
NEWTON_TOL = 1e-10


@dataclass(frozen=True)
class SteadyParams:
    """Nonlinear bicycle parameters: m (kg), iz (kg m^2), a, b, h (m), axle c_f, c_r (N/rad), axle fz_f, fz_r (N)."""

    m: float
    iz: float
    a: float
    b: float
    h: float
    c_f: float
    c_r: float
    fz_f: float
    fz_r: float

    @classmethod
    def of(cls, vehicle: Vehicle) -> SteadyParams:
        c_f, c_r = vehicle.axle_cornering_stiffness
        fz_f, fz_r = (2.0 * f for f in vehicle.static_wheel_load_n)
        return cls(m=vehicle.mass_kg, iz=vehicle.yaw_inertia_kgm2, a=vehicle.cg_to_front_m,
                   b=vehicle.cg_to_rear_m, h=vehicle.cg_height_m, c_f=c_f, c_r=c_r, fz_f=fz_f, fz_r=fz_r)


@dataclass(frozen=True)
class SteadyState:
    """Steady-state sideslip beta = atan(v/u) (rad), yaw rate r (rad/s), lateral acceleration a_y = u r (m/s^2)."""

    beta: np.ndarray
    r: np.ndarray
    ay: np.ndarray

    def __iter__(self):  # beta, r, ay = steady_state(...)
        return iter((self.beta, self.r, self.ay))


@dataclass(frozen=True)
class Limit:
    """The steady state at the steering limit. ``kind``: 'front' or 'rear' (that axle at alpha_sl) or 'fold'
    (a saddle-node of steady states before either axle saturates: load transfer weakened an axle first)."""

    delta: float
    beta: float
    r: float
    ay: float
    kind: str


@dataclass(frozen=True)
class Nullclines:
    """Phase-plane curves and field of the nonlinear bicycle model at one road-wheel angle.

    ``beta_vdot0[i]``: the sideslip (rad) where v_dot = 0 at yaw rate ``r_grid[i]`` (NaN: none in the beta range);
    ``r_rdot0[j]``: the yaw rate (rad/s) where r_dot = 0 at sideslip ``beta_grid[j]`` (NaN: none in the r range).
    ``beta_dot``, ``r_dot``: the vector field on the mesh, shape (len(r_grid), len(beta_grid)).
    """

    beta_grid: np.ndarray
    r_grid: np.ndarray
    beta_vdot0: np.ndarray
    r_rdot0: np.ndarray
    beta_dot: np.ndarray
    r_dot: np.ndarray


def _fiala(alpha, fz, mu, c_alpha):
    """Fiala axle force, thesis sign (F = C tan(alpha) for small alpha), C1 via the clipped tan(alpha)."""
    z_sl = 3.0 * mu * fz / c_alpha  # tan(alpha_sl)
    z = ca.fmin(ca.fmax(ca.tan(alpha), -z_sl), z_sl)
    return c_alpha * z - c_alpha ** 2 / (3.0 * mu * fz) * ca.fabs(z) * z \
        + c_alpha ** 3 / (27.0 * mu ** 2 * fz ** 2) * z ** 3


@functools.lru_cache(maxsize=64)
def _functions(vehicle: Vehicle, vx: float, mu: float, load_transfer: bool) -> dict[str, ca.Function]:
    if not vx > 0 or not mu > 0:
        raise ValueError(f"steady states need vx > 0 and mu > 0, got vx={vx}, mu={mu}")
    p = SteadyParams.of(vehicle)
    u, L = vx, p.a + p.b
    v, r, delta = ca.SX.sym("v"), ca.SX.sym("r"), ca.SX.sym("delta")
    ax = -v * r if load_transfer else 0.0  # accelerometer a_x at constant speed
    dfz = p.m * ax * p.h / L  # quasi-static longitudinal load transfer (N)
    fz_f, fz_r = p.fz_f - dfz, p.fz_r + dfz
    alpha_f = delta - ca.atan((v + p.a * r) / u)  # eq. 4.3, exact
    alpha_r = ca.atan((p.b * r - v) / u)
    f_yf = _fiala(alpha_f, fz_f, mu, p.c_f) * ca.cos(delta)
    f_yr = _fiala(alpha_r, fz_r, mu, p.c_r)
    v_dot = (f_yf + f_yr) / p.m - u * r  # eq. 4.2
    r_dot = (p.a * f_yf - p.b * f_yr) / p.iz
    s_f = ca.tan(alpha_f) * p.c_f / (3.0 * mu * fz_f)  # utilisation tan(alpha)/tan(alpha_sl); 1 at the peak
    s_r = ca.tan(alpha_r) * p.c_r / (3.0 * mu * fz_r)
    x = ca.vertcat(v, r)
    opts = {"abstol": NEWTON_TOL, "max_iter": 60, "error_on_fail": False}
    fns = {
        "f": ca.Function("f", [v, r, delta], [v_dot, r_dot, s_f, s_r]),
        "solve": ca.rootfinder("solve", "newton", ca.Function("g", [x, delta], [ca.vertcat(v_dot, r_dot)]), opts),
    }
    jac = ca.jacobian(ca.vertcat(v_dot, r_dot), x)
    det = ca.det(jac)
    det0 = float(ca.Function("det0", [v, r, delta], [det])(0.0, 0.0, 0.0))
    y = ca.vertcat(v, r, delta)
    fns["fold"] = ca.rootfinder("fold", "newton", ca.Function(
        "g_fold", [y, ca.SX.sym("unused")], [ca.vertcat(v_dot, r_dot, det / det0)]), opts)  # saddle-node
    for name, s in (("front", s_f), ("rear", s_r)):
        y = ca.vertcat(v, r, delta)
        g = ca.Function("g_" + name, [y, ca.SX.sym("unused")], [ca.vertcat(v_dot, r_dot, s - 1.0)])
        fns["limit_" + name] = ca.rootfinder("limit_" + name, "newton", g, opts)
    return fns


def _newton(fn: ca.Function, x0, p) -> np.ndarray | None:
    x = np.asarray(fn(x0, p)).ravel()
    if not fn.stats()["success"] or not np.all(np.isfinite(x)):
        return None
    return x


def _step(vehicle: Vehicle, vx: float, mu: float) -> float:
    """Continuation step: DELTA_STEP_RAD, or 1/50 of the kinematic steer L mu g / vx^2 at low speed."""
    return max(DELTA_STEP_RAD, vehicle.wheelbase_m * mu * G / vx ** 2 / 50.0)


def _march(vehicle, vx, mu, load_transfer, targets):
    """Continuation from delta = 0 through the sorted targets (same sign); (v, r) per target, NaN past the branch."""
    fns = _functions(vehicle, float(vx), float(mu), bool(load_transfer))
    out = np.full((len(targets), 2), np.nan)
    x, d_prev, h = np.zeros(2), 0.0, _step(vehicle, vx, mu)
    for i, d in enumerate(targets):
        n = max(1, int(np.ceil(abs(d - d_prev) / h)))
        for d_k in np.linspace(d_prev, d, n + 1)[1:]:
            x_new = _newton(fns["solve"], x, d_k)
            if x_new is None:
                return out
            x = x_new
        out[i], d_prev = x, d
    return out


def steady_state(vehicle: Vehicle, vx: float, mu: float, delta, load_transfer: bool = False) -> SteadyState:
    """Steady state (beta rad, r rad/s, a_y m/s^2) at road-wheel angle(s) ``delta`` (rad), speed vx (m/s).

    Each angle is reached by continuation from delta = 0 along the branch of steady states that starts at
    straight running; past a fold of that branch (a saddle-node: no steady state) the result is NaN.
    """
    d = np.asarray(delta, dtype=float)
    flat = d.ravel()
    vr = np.zeros((flat.size, 2))
    for sign in (1.0, -1.0):
        idx = np.flatnonzero(sign * flat > 0)
        order = idx[np.argsort(sign * flat[idx])]
        vr[order] = _march(vehicle, vx, mu, load_transfer, flat[order])
    v, r = vr[:, 0].reshape(d.shape), vr[:, 1].reshape(d.shape)
    return SteadyState(beta=np.arctan(v / vx), r=r, ay=vx * r)


def _bisect_limit(fns, x: np.ndarray, lo: float, hi: float, iterations: int = 50) -> tuple[float, np.ndarray]:
    """The largest angle in [lo, hi] whose branch state (continued from x at lo) is solved with no axle saturated
    (|s| < 1) or folded, to ~(hi - lo) / 2^50: the fallback where the exact limit equations do not converge."""
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        xm = _newton(fns["solve"], x, mid)
        if xm is None or np.max(np.abs(np.asarray(fns["f"](xm[0], xm[1], mid)[2:]).ravel())) >= 1.0:
            hi = mid
        else:
            lo, x = mid, xm
    return float(lo), x


def limit_state(vehicle: Vehicle, vx: float, mu: float, load_transfer: bool = False) -> Limit:
    """The steady state at the steering limit (positive delta; the model is odd in delta)."""
    fns = _functions(vehicle, float(vx), float(mu), bool(load_transfer))
    h = _step(vehicle, vx, mu)
    x, d = np.zeros(2), 0.0
    while d < DELTA_MAX_RAD:
        x_new = _newton(fns["solve"], x, d + h)
        s = None if x_new is None else np.asarray(fns["f"](x_new[0], x_new[1], d + h)[2:]).ravel()
        if x_new is None or np.max(np.abs(s)) >= 1.0:  # saturation or fold within (d, d + h]: solve exactly
            found = []
            for kind in ("front", "rear", "fold"):
                y = _newton(fns["limit_" + kind] if kind != "fold" else fns["fold"], np.array([x[0], x[1], d]), 0.0)
                if y is None or not d - 1e-9 <= y[2] <= d + h + 1e-9:
                    continue
                s_fr = np.abs(np.asarray(fns["f"](*y)[2:]).ravel())
                on_branch = _newton(fns["solve"], x, y[2])  # the candidate must lie on the branch from x
                if np.all(s_fr <= 1.0 + 1e-9) and on_branch is not None and np.allclose(on_branch, y[:2], atol=1e-6):
                    found.append((y[2], kind, y))
            if not found:  # the exact limit's Newton did not converge: bisect the step for the first saturation
                d_lim, (v, r) = _bisect_limit(fns, x, d, d + h)
                return Limit(delta=d_lim, beta=float(np.arctan(v / vx)), r=float(r), ay=float(vx * r),
                             kind="bisected")
            d_lim, kind, (v, r, _) = min(found, key=lambda c: c[0])
            return Limit(delta=float(d_lim), beta=float(np.arctan(v / vx)), r=float(r), ay=float(vx * r), kind=kind)
        x, d = x_new, d + h
    raise ValueError(f"{vehicle.name} at vx={vx} m/s does not reach the friction limit (mu={mu}) with road-wheel "
                     f"angles below {DELTA_MAX_RAD} rad")


def limit_steer(vehicle: Vehicle, vx: float, mu: float, load_transfer: bool = False) -> float:
    """Road-wheel angle (rad) of the steering limit at speed vx (m/s) and friction mu; see the module docstring."""
    return limit_state(vehicle, vx, mu, load_transfer).delta


def derivatives(vehicle: Vehicle, vx: float, mu: float, delta: float, beta, r,
                load_transfer: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(v_dot m/s^2, r_dot rad/s^2) of the nonlinear model at sideslip(s) beta (rad) and yaw rate(s) r (rad/s)."""
    fns = _functions(vehicle, float(vx), float(mu), bool(load_transfer))
    beta, r = np.broadcast_arrays(np.asarray(beta, dtype=float), np.asarray(r, dtype=float))
    n = beta.size
    fm = fns["f"].map(n)
    out = fm(vx * np.tan(beta.ravel())[None, :], r.ravel()[None, :], np.full((1, n), float(delta)))
    return np.asarray(out[0]).reshape(beta.shape), np.asarray(out[1]).reshape(beta.shape)


def nullclines(vehicle: Vehicle, vx: float, mu: float, delta: float, beta_grid, r_grid,
               load_transfer: bool = False) -> Nullclines:
    """The v_dot = 0 and r_dot = 0 curves of the beta–r phase plane at road-wheel angle delta (rad).

    v_dot falls monotonically with v at fixed r (both slip angles fall) and r_dot with r at fixed v, so each
    curve is a function: beta(r) for v_dot = 0 and r(beta) for r_dot = 0, found by bisection inside the grid's
    range (where an axle is saturated over an interval, the bisection returns one point of it).
    """
    beta_grid = np.asarray(beta_grid, dtype=float)
    r_grid = np.asarray(r_grid, dtype=float)
    f = functools.partial(derivatives, vehicle, vx, mu, delta, load_transfer=load_transfer)

    def bisect(g, lo, hi, n):
        lo, hi = np.full(n, lo), np.full(n, hi)
        g_lo, g_hi = g(lo), g(hi)
        ok = np.sign(g_lo) * np.sign(g_hi) <= 0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            g_mid = g(mid)
            left = np.sign(g_mid) == np.sign(g_lo)
            lo, g_lo = np.where(left, mid, lo), np.where(left, g_mid, g_lo)
            hi = np.where(left, hi, mid)
        return np.where(ok, 0.5 * (lo + hi), np.nan)

    beta_vdot0 = bisect(lambda b: f(b, r_grid)[0], beta_grid.min(), beta_grid.max(), r_grid.size)
    r_rdot0 = bisect(lambda r: f(beta_grid, r)[1], r_grid.min(), r_grid.max(), beta_grid.size)
    bb, rr = np.meshgrid(beta_grid, r_grid)
    v_dot, r_dot = f(bb, rr)
    v = vx * np.tan(bb)
    beta_dot = vx * v_dot / (vx * vx + v * v)  # d/dt atan(v / u) at constant u
    return Nullclines(beta_grid=beta_grid, r_grid=r_grid, beta_vdot0=beta_vdot0, r_rdot0=r_rdot0,
                      beta_dot=beta_dot, r_dot=r_dot)


__all__ = [
    "G",
    "Limit",
    "Nullclines",
    "SteadyParams",
    "SteadyState",
    "derivatives",
    "limit_state",
    "limit_steer",
    "nullclines",
    "steady_state",
]
