"""Local Gaussian-process regression (thesis section 3.2) with exact small dense linear algebra in numba.

Model as MATLAB ``fitrgp(x, y, 'KernelFunction', 'squaredexponential')`` with its defaults: constant basis
(mean beta, profiled out by generalised least squares), isotropic squared-exponential kernel
k(x, x') = sf^2 exp(-|x - x'|^2 / (2 ell^2)), Gaussian noise sn^2, hyperparameters (ell, sf, sn) by maximum
marginal likelihood from ell0 = mean(std(X)), sf0 = sn0 = std(y)/sqrt(2), with sn >= 1e-2 std(y).
Inputs are the scaled coordinates of :mod:`estimator.selection` centred on the query.

Prediction of a new observation: mean beta + k*^T alpha, variance
sf^2 - k*^T K^-1 k* + (1 - 1^T K^-1 k*)^2 / (1^T K^-1 1) + sn^2 (the last-but-one term is the uncertainty of beta).
``honest`` intervals add (density_gain (rho - 1)_+ s)^2, rho = mean neighbour distance / the store's typical
mean neighbour distance, s = sqrt(sf^2 + sn^2), and the between-group variance of the neighbours' targets
grouped by vehicle (reference sources that disagree).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .selection import MODE_NEIGHBOURS, _tree_query, scaled_point

Z95 = 1.959963984540054
HYPERPARAMETER_MODES = ("per_estimate", "fast")
INTERVALS = ("gp", "honest")
_LOG2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class GPRSettings:
    """``n_neighbours`` nearest points per estimate; ``hyperparameters``: ``per_estimate`` (max marginal
    likelihood at every estimate) or ``fast`` (fitted once per store on ``fast_fit_points`` sampled
    neighbourhoods drawn with ``fast_fit_seed``); ``interval``: ``gp`` or ``honest``."""

    n_neighbours: int = 30
    hyperparameters: str = "per_estimate"
    interval: str = "honest"
    density_gain: float = 1.0
    max_iter: int = 60
    fast_fit_points: int = 256
    fast_fit_seed: int = 0

    def __post_init__(self) -> None:
        if self.n_neighbours < 2:
            raise ValueError("GPRSettings: n_neighbours must be >= 2")
        if self.hyperparameters not in HYPERPARAMETER_MODES:
            raise ValueError(f"GPRSettings: hyperparameters must be one of {HYPERPARAMETER_MODES}")
        if self.interval not in INTERVALS:
            raise ValueError(f"GPRSettings: interval must be one of {INTERVALS}")
        if self.density_gain < 0 or self.max_iter < 0 or self.fast_fit_points < 1:
            raise ValueError("GPRSettings: density_gain, max_iter >= 0 and fast_fit_points >= 1 required")


@numba.njit(cache=True)
def _sqdist(Z: np.ndarray) -> np.ndarray:
    n, d = Z.shape
    D2 = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.0
            for k in range(d):
                t = Z[i, k] - Z[j, k]
                s += t * t
            D2[i, j] = s
            D2[j, i] = s
    return D2


@numba.njit(cache=True)
def _cholesky(K: np.ndarray) -> tuple:
    n = K.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = K[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s <= 0.0:
            return L, False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = K[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    return L, True


@numba.njit(cache=True)
def _solve_lower(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = L.shape[0]
    x = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    return x


@numba.njit(cache=True)
def _solve_upper_t(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = L.shape[0]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@numba.njit(cache=True)
def _chol_solve(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    return _solve_upper_t(L, _solve_lower(L, b))


@numba.njit(cache=True)
def _factor(D2: np.ndarray, y: np.ndarray, p: np.ndarray) -> tuple:
    """K, Cholesky factor, ok flag, K^-1 1, beta, alpha = K^-1 (y - beta) for log-hyperparameters p."""
    n = y.shape[0]
    ell2 = math.exp(2.0 * p[0])
    sf2 = math.exp(2.0 * p[1])
    sn2 = math.exp(2.0 * p[2])
    Kf = np.empty((n, n))
    K = np.empty((n, n))
    for i in range(n):  # D2 is symmetric: each exp once
        v = sf2 * math.exp(-0.5 * D2[i, i] / ell2)
        Kf[i, i] = v
        K[i, i] = v + sn2
        for j in range(i + 1, n):
            v = sf2 * math.exp(-0.5 * D2[i, j] / ell2)
            Kf[i, j] = v
            Kf[j, i] = v
            K[i, j] = v
            K[j, i] = v
    L, ok = _cholesky(K)
    if not ok:
        return Kf, L, False, np.zeros(n), 0.0, np.zeros(n)
    a1 = _chol_solve(L, np.ones(n))
    ay = _chol_solve(L, y)
    beta = ay.sum() / a1.sum()
    alpha = ay - beta * a1
    return Kf, L, True, a1, beta, alpha


@numba.njit(cache=True)
def _nlml_grad(D2s: np.ndarray, ys: np.ndarray, p: np.ndarray, want_grad: bool) -> tuple:
    """Sum over neighbourhoods m of the negative log marginal likelihood (beta profiled) and its gradient in p."""
    total = 0.0
    g = np.zeros(3)
    ell2 = math.exp(2.0 * p[0])
    sn2 = math.exp(2.0 * p[2])
    for m in range(ys.shape[0]):
        D2 = D2s[m]
        y = ys[m]
        n = y.shape[0]
        Kf, L, ok, _a1, beta, alpha = _factor(D2, y, p)
        if not ok:
            return np.inf, g
        nl = 0.5 * ((y - beta) @ alpha) + 0.5 * n * _LOG2PI
        for i in range(n):
            nl += math.log(L[i, i])
        total += nl
        if not want_grad:
            continue
        T = np.zeros((n, n))  # K^-1 = T T^T, T = (L^-1)^T stored so that every inner loop runs along a row
        for j in range(n):
            T[j, j] = 1.0 / L[j, j]
            for i in range(j + 1, n):
                s = 0.0
                for k in range(j, i):
                    s -= L[i, k] * T[j, k]
                T[j, i] = s / L[i, i]
        for i in range(n):
            for j in range(i, n):
                kij = 0.0
                for k in range(j, n):
                    kij += T[i, k] * T[j, k]
                w = kij - alpha[i] * alpha[j]
                c = 1.0 if i == j else 2.0
                g[0] += c * 0.5 * w * Kf[i, j] * D2[i, j] / ell2
                g[1] += c * w * Kf[i, j]
                if i == j:
                    g[2] += sn2 * w
    return total, g


@numba.njit(cache=True)
def _ray(p: np.ndarray, step: np.ndarray, t: float, q: np.ndarray) -> bool:
    """Whether the projected trial q = clip(p + t step) is p + t step in every coordinate but those held at a
    bound, so that every shorter trial lies on the same ray from p (the projection changes nothing else)."""
    for i in range(p.shape[0]):
        if q[i] != p[i] + t * step[i] and q[i] != p[i]:
            return False
    return True


@numba.njit(cache=True)
def _minimise(D2s: np.ndarray, ys: np.ndarray, p0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              max_iter: int) -> np.ndarray:
    """Projected BFGS with backtracking (Armijo) line search on the box lo <= p <= hi.

    A line search ends early when a failed trial is uphill on a ray that every shorter trial keeps (:func:`_ray`):
    at a bound (noise-free neighbourhoods put sn on its floor) the projected step often turns uphill, and the 30
    halvings that followed all failed but for rounding-level "improvements" (|dp| < 2e-5), 44 of the 49 NLML
    evaluations of an estimate on the shipped logs; the exit halves the cost of a per-estimate fit. The search
    ends there as it did before (the projection is not an active-set method): on the shipped logs it stops a
    median 3.7 nats short of the box optimum that scipy's L-BFGS-B finds, which was measured not to help
    (held-out RMSE on 12 logs 0.2608 as is, 0.2613 at the box optimum)."""
    p = np.minimum(np.maximum(p0.copy(), lo), hi)
    f, g = _nlml_grad(D2s, ys, p, True)
    if not np.isfinite(f):
        return p
    B = np.eye(3)
    for _ in range(max_iter):
        step = -(B @ g)
        if g @ step >= 0.0:
            B = np.eye(3)
            step = -g
        t = 1.0
        improved = False
        for _ls in range(30):
            q = np.minimum(np.maximum(p + t * step, lo), hi)
            fq, _g = _nlml_grad(D2s, ys, q, False)
            slope = g @ (q - p)
            if np.isfinite(fq) and fq <= f + 1e-4 * slope:
                improved = True
                break
            if slope >= 0.0 and _ray(p, step, t, q):
                break  # uphill along a ray that shorter steps keep: they fail too (to first order)
            t *= 0.5
        if not improved:
            break
        fq, gq = _nlml_grad(D2s, ys, q, True)
        s = q - p
        yk = gq - g
        sy = s @ yk
        if sy > 1e-12:
            rho = 1.0 / sy
            I = np.eye(3)
            B = (I - rho * np.outer(s, yk)) @ B @ (I - rho * np.outer(yk, s)) + rho * np.outer(s, s)
        converged = abs(f - fq) < 1e-9 * (1.0 + abs(f)) or np.abs(s).max() < 1e-7
        p, f, g = q, fq, gq
        if converged or np.abs(g).max() < 1e-6:
            break
    return p


@numba.njit(cache=True)
def initial_hyperparameters(Z: np.ndarray, y: np.ndarray) -> tuple:
    """fitrgp defaults: (log p0, lower bounds, upper bounds) from inputs Z (shape (k, d)) and targets y (shape (k,))."""
    n, d = Z.shape
    sx = 0.0
    for k in range(d):
        sx += Z[:, k].std()
    sx = max(sx / d, 1e-6)
    sy = max(y.std() * math.sqrt(n / max(n - 1.0, 1.0)), 1e-9)
    p0 = np.array([math.log(sx), math.log(sy / math.sqrt(2.0)), math.log(sy / math.sqrt(2.0))])
    lo = np.array([math.log(sx) - 9.0, math.log(sy) - 9.0, math.log(1e-2 * sy)])
    hi = np.array([math.log(sx) + 9.0, math.log(sy) + 5.0, math.log(sy) + 5.0])
    return p0, lo, hi


@numba.njit(cache=True)
def gpr_predict(Z: np.ndarray, y: np.ndarray, zq: np.ndarray, p: np.ndarray, fit: bool, max_iter: int) -> tuple:
    """Mean, observation variance, fitted log-hyperparameters (ell, sf, sn) at zq from neighbours Z, y, and
    whether the kernel matrix was factorised: when its Cholesky factorisation fails the answer is the
    neighbours' mean and variance, flagged False (the caller marks the estimate invalid).

    Z: (k, d) scaled inputs; y: (k,); zq: (d,); p: log-hyperparameters used when ``fit`` is False.
    """
    k, d = Z.shape
    Zc = np.empty((k, d))
    for i in range(k):
        for j in range(d):
            Zc[i, j] = Z[i, j] - zq[j]
    D2 = _sqdist(Zc)
    if fit:
        if y.std() <= 1e-12 * (1.0 + abs(y.mean())):
            return y.mean(), 0.0, p, True
        p0, lo, hi = initial_hyperparameters(Zc, y)
        D2s = D2.reshape((1, k, k))
        ys = y.reshape((1, k))
        p = _minimise(D2s, ys, p0, lo, hi, max_iter)
    _Kf, L, ok, a1, beta, alpha = _factor(D2, y, p)
    if not ok:
        return y.mean(), y.var(), p, False
    ell2 = math.exp(2.0 * p[0])
    sf2 = math.exp(2.0 * p[1])
    sn2 = math.exp(2.0 * p[2])
    ks = np.empty(k)
    for i in range(k):
        s = 0.0
        for j in range(d):
            s += Zc[i, j] * Zc[i, j]
        ks[i] = sf2 * math.exp(-0.5 * s / ell2)
    mean = beta + ks @ alpha
    v = _solve_lower(L, ks)
    u = 1.0 - a1 @ ks
    var = sf2 - v @ v + u * u / a1.sum() + sn2
    return mean, max(var, sn2), p, True


@numba.njit(cache=True)
def gpr_tree_neighbours(x, lo, hi, slo, scale, tree, Z, y, k, k_max, guess):
    """The selection of one streaming GPR estimate in a single call, the same floats as the step by step path
    (as :func:`estimator.nw.nw_tree_step` for NW): extrapolation flag (x outside [lo, hi]), scaled
    z = (x - slo) * scale, the k nearest by :func:`estimator.selection._tree_query` (``tree``:
    :attr:`RotatedTree.arrays`, ``guess`` as there) and their rows of Z (n, d) and y (n,).
    Returns (z, distances (k,), indices (k,), Z rows (k, d), targets (k,), ellipsoid count capped at k_max + 1,
    squared (k_max + 1)-th distance or -1, extrapolating, z finite); a non-finite z searches nothing."""
    d = x.shape[0]
    z, extrapolating, finite = scaled_point(x, lo, hi, slo, scale)
    if not finite:
        return (z, np.empty(0), np.empty(0, dtype=np.int64), np.empty((0, d)), np.empty(0), 0, -1.0,
                extrapolating, False)
    idx, d2, n_ell, dcap2 = _tree_query(tree, z, MODE_NEIGHBOURS, k, k_max, guess)
    m = idx.shape[0]
    dist = np.sqrt(d2)
    Zk = np.empty((m, d))
    yk = np.empty(m)
    for j in range(m):
        yk[j] = y[idx[j]]
        for i in range(d):
            Zk[j, i] = Z[idx[j], i]
    return z, dist, idx, Zk, yk, n_ell, dcap2, extrapolating, True


def fit_global_hyperparameters(Zs: np.ndarray, ys: np.ndarray, max_iter: int = 100) -> np.ndarray:
    """Fast mode: one set of log-hyperparameters maximising the summed marginal likelihood of m neighbourhoods.

    Zs: (m, k, d) neighbourhoods already centred; ys: (m, k).
    """
    m, _k, _ = Zs.shape
    D2s = np.stack([_sqdist(np.ascontiguousarray(Zs[i])) for i in range(m)])
    yc = ys - ys.mean(axis=1, keepdims=True)
    p0s = [initial_hyperparameters(np.ascontiguousarray(Zs[i]), np.ascontiguousarray(ys[i])) for i in range(m)]
    p0 = np.median(np.stack([p[0] for p in p0s]), axis=0)
    sy = max(float(np.sqrt(np.mean(yc * yc))), 1e-9)
    lo = np.array([p0[0] - 9.0, np.log(sy) - 9.0, np.log(1e-3 * sy)])
    hi = np.array([p0[0] + 9.0, np.log(sy) + 5.0, np.log(sy) + 5.0])
    return _minimise(D2s, np.ascontiguousarray(ys), p0, lo, hi, max_iter)


@numba.njit(cache=True)
def between_group_variance(y: np.ndarray, groups: np.ndarray) -> float:
    """Variance of the group means of y (weighted by group size) around the overall mean; 0 for one group."""
    n = y.shape[0]
    mean = y.mean()
    total = 0.0
    done = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        if done[i]:
            continue
        s = 0.0
        c = 0
        for j in range(i, n):
            if groups[j] == groups[i]:
                s += y[j]
                c += 1
                done[j] = True
        gm = s / c
        total += c * (gm - mean) * (gm - mean)
    return total / n


__all__ = [
    "HYPERPARAMETER_MODES",
    "INTERVALS",
    "Z95",
    "GPRSettings",
    "between_group_variance",
    "fit_global_hyperparameters",
    "gpr_predict",
    "gpr_tree_neighbours",
    "initial_hyperparameters",
]
