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
from velheal.jitcache import load_without_refresh

from .nw import H_FLOOR, nw_from_distances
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
def _cholesky(Kf: np.ndarray, sn2: float) -> tuple:
    """Lower Cholesky factor L of K = Kf + sn2 I (shape (n, n)) and whether K is positive definite:
    L_ij = (K_ij - sum_{k<j} L_ik L_jk) / L_jj with k ascending, four rows' sums advanced together (independent
    chains: 1.3x; the floats are those of one row at a time)."""
    n = Kf.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = Kf[j, j] + sn2
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s <= 0.0:
            return L, False
        ljj = math.sqrt(s)
        L[j, j] = ljj
        i = j + 1
        while i + 4 <= n:
            t0 = Kf[i, j]
            t1 = Kf[i + 1, j]
            t2 = Kf[i + 2, j]
            t3 = Kf[i + 3, j]
            for k in range(j):
                ljk = L[j, k]
                t0 -= L[i, k] * ljk
                t1 -= L[i + 1, k] * ljk
                t2 -= L[i + 2, k] * ljk
                t3 -= L[i + 3, k] * ljk
            L[i, j] = t0 / ljj
            L[i + 1, j] = t1 / ljj
            L[i + 2, j] = t2 / ljj
            L[i + 3, j] = t3 / ljj
            i += 4
        while i < n:
            t = Kf[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / ljj
            i += 1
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
def _chol_solve2(L: np.ndarray, b1: np.ndarray, b2: np.ndarray) -> tuple:
    """K^-1 b1 and K^-1 b2 for K = L L^T (forward then back substitution, each sum in index order; the two
    right-hand sides interleaved)."""
    n = L.shape[0]
    c1 = np.empty(n)
    c2 = np.empty(n)
    for i in range(n):
        s1 = b1[i]
        s2 = b2[i]
        for k in range(i):
            lik = L[i, k]
            s1 -= lik * c1[k]
            s2 -= lik * c2[k]
        c1[i] = s1 / L[i, i]
        c2[i] = s2 / L[i, i]
    x1 = np.empty(n)
    x2 = np.empty(n)
    for i in range(n - 1, -1, -1):
        s1 = c1[i]
        s2 = c2[i]
        for k in range(i + 1, n):
            lki = L[k, i]
            s1 -= lki * x1[k]
            s2 -= lki * x2[k]
        x1[i] = s1 / L[i, i]
        x2[i] = s2 / L[i, i]
    return x1, x2


@numba.njit(cache=True)
def _factor(D2: np.ndarray, y: np.ndarray, p: np.ndarray) -> tuple:
    """Kf (the noise-free kernel), the Cholesky factor of K = Kf + sn^2 I, ok flag, K^-1 1, beta,
    alpha = K^-1 (y - beta) for log-hyperparameters p."""
    n = y.shape[0]
    ell2 = math.exp(2.0 * p[0])
    sf2 = math.exp(2.0 * p[1])
    sn2 = math.exp(2.0 * p[2])
    Kf = np.empty((n, n))
    for i in range(n):  # D2 is symmetric: each exp once
        Kf[i, i] = sf2 * math.exp(-0.5 * D2[i, i] / ell2)
        for j in range(i + 1, n):
            v = sf2 * math.exp(-0.5 * D2[i, j] / ell2)
            Kf[i, j] = v
            Kf[j, i] = v
    L, ok = _cholesky(Kf, sn2)
    if not ok:
        return Kf, L, False, np.zeros(n), 0.0, np.zeros(n)
    a1, ay = _chol_solve2(L, np.ones(n), y)
    beta = ay.sum() / a1.sum()
    alpha = ay - beta * a1
    return Kf, L, True, a1, beta, alpha


@numba.njit(cache=True)
def _nlml_one(D2: np.ndarray, y: np.ndarray, p: np.ndarray) -> tuple:
    """Negative log marginal likelihood (beta profiled) of one neighbourhood, whether K was positive definite,
    and the factors its gradient needs (Kf, L, alpha)."""
    n = y.shape[0]
    Kf, L, ok, _a1, beta, alpha = _factor(D2, y, p)
    if not ok:
        return np.inf, False, Kf, L, alpha
    nl = 0.5 * ((y - beta) @ alpha) + 0.5 * n * _LOG2PI
    for i in range(n):
        nl += math.log(L[i, i])
    return nl, True, Kf, L, alpha


@numba.njit(cache=True)
def _inverse_factor_t(L: np.ndarray) -> np.ndarray:
    """T = (L^-1)^T (shape (n, n), upper triangular) row by row, T_ji = -sum_{k=j}^{i-1} L_ik T_jk / L_ii with
    k ascending; the rows are independent, so four are advanced together (the floats of one at a time)."""
    n = L.shape[0]
    T = np.zeros((n, n))
    j = 0
    while j < n:
        b = min(4, n - j)
        for m in range(b):  # the block's own triangle, one row at a time
            r = j + m
            T[r, r] = 1.0 / L[r, r]
            for i in range(r + 1, j + b):
                s = 0.0
                for k in range(r, i):
                    s -= L[i, k] * T[r, k]
                T[r, i] = s / L[i, i]
        if b < 4:
            for r in range(j, j + b):
                for i in range(j + b, n):
                    s = 0.0
                    for k in range(r, i):
                        s -= L[i, k] * T[r, k]
                    T[r, i] = s / L[i, i]
            break
        for i in range(j + 4, n):
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            s0 -= L[i, j] * T[j, j]
            s0 -= L[i, j + 1] * T[j, j + 1]
            s1 -= L[i, j + 1] * T[j + 1, j + 1]
            s0 -= L[i, j + 2] * T[j, j + 2]
            s1 -= L[i, j + 2] * T[j + 1, j + 2]
            s2 -= L[i, j + 2] * T[j + 2, j + 2]
            s3 = 0.0
            for k in range(j + 3, i):
                lik = L[i, k]
                s0 -= lik * T[j, k]
                s1 -= lik * T[j + 1, k]
                s2 -= lik * T[j + 2, k]
                s3 -= lik * T[j + 3, k]
            lii = L[i, i]
            T[j, i] = s0 / lii
            T[j + 1, i] = s1 / lii
            T[j + 2, i] = s2 / lii
            T[j + 3, i] = s3 / lii
        j += 4
    return T


@numba.njit(cache=True)
def _grad_one(D2: np.ndarray, Kf: np.ndarray, L: np.ndarray, alpha: np.ndarray, p: np.ndarray,
              g: np.ndarray) -> None:
    """Add one neighbourhood's NLML gradient in p to g (shape (3,)) from its factors (:func:`_nlml_one`):
    w_ij = (K^-1)_ij - alpha_i alpha_j against dK/dp, summed in (i, j >= i) order, K^-1 = T T^T
    (:func:`_inverse_factor_t`), (K^-1)_ij = sum_{k>=j} T_ik T_jk with k ascending, four j at a time."""
    n = alpha.shape[0]
    ell2 = math.exp(2.0 * p[0])
    sn2 = math.exp(2.0 * p[2])
    T = _inverse_factor_t(L)
    kij = np.empty(n)
    for i in range(n):
        j = i
        while j + 4 <= n:
            Ti = T[i]
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            a0 += Ti[j] * T[j, j]
            a0 += Ti[j + 1] * T[j, j + 1]
            a1 += Ti[j + 1] * T[j + 1, j + 1]
            a0 += Ti[j + 2] * T[j, j + 2]
            a1 += Ti[j + 2] * T[j + 1, j + 2]
            a2 += Ti[j + 2] * T[j + 2, j + 2]
            a3 = 0.0
            for k in range(j + 3, n):
                tik = Ti[k]
                a0 += tik * T[j, k]
                a1 += tik * T[j + 1, k]
                a2 += tik * T[j + 2, k]
                a3 += tik * T[j + 3, k]
            kij[j] = a0
            kij[j + 1] = a1
            kij[j + 2] = a2
            kij[j + 3] = a3
            j += 4
        while j < n:
            s = 0.0
            for k in range(j, n):
                s += T[i, k] * T[j, k]
            kij[j] = s
            j += 1
        for j in range(i, n):
            w = kij[j] - alpha[i] * alpha[j]
            c = 1.0 if i == j else 2.0
            g[0] += c * 0.5 * w * Kf[i, j] * D2[i, j] / ell2
            g[1] += c * w * Kf[i, j]
            if i == j:
                g[2] += sn2 * w


@numba.njit(cache=True)
def _nlml_grad(D2s: np.ndarray, ys: np.ndarray, p: np.ndarray, want_grad: bool) -> tuple:
    """Sum over neighbourhoods m of the negative log marginal likelihood (beta profiled) and its gradient in p."""
    total = 0.0
    g = np.zeros(3)
    for m in range(ys.shape[0]):
        nl, ok, Kf, L, alpha = _nlml_one(D2s[m], ys[m], p)
        if not ok:
            return np.inf, g
        total += nl
        if want_grad:
            _grad_one(D2s[m], Kf, L, alpha, p, g)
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
    single = ys.shape[0] == 1  # one neighbourhood: the accepted trial's factors give its gradient
    for _ in range(max_iter):
        step = -(B @ g)
        if g @ step >= 0.0:
            B = np.eye(3)
            step = -g
        t = 1.0
        improved = False
        for _ls in range(30):
            q = np.minimum(np.maximum(p + t * step, lo), hi)
            if single:
                nl, ok, Kf, L, alpha = _nlml_one(D2s[0], ys[0], q)
                fq = 0.0 + nl if ok else np.inf  # _nlml_grad's sum of one term
            else:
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
        if single:
            gq = np.zeros(3)
            _grad_one(D2s[0], Kf, L, alpha, q, gq)
        else:
            fq, gq = _nlml_grad(D2s, ys, q, True)
        s = q - p
        yk = gq - g
        sy = s @ yk
        if sy > 1e-12:
            rho = 1.0 / sy
            I = np.eye(3)
            B = (I - rho * _outer(s, yk)) @ B @ (I - rho * _outer(yk, s)) + rho * _outer(s, s)
        converged = abs(f - fq) < 1e-9 * (1.0 + abs(f)) or np.abs(s).max() < 1e-7
        p, f, g = q, fq, gq
        if converged or np.abs(g).max() < 1e-6:
            break
    return p


@numba.njit(cache=True)
def _outer(a, b):
    """np.outer(a, b) for 1-d a, b (the same products; numba's np.outer took 2 s of the first compile)."""
    out = np.empty((a.shape[0], b.shape[0]))
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            out[i, j] = a[i] * b[j]
    return out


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


@numba.njit(cache=True)
def _np_block(a: np.ndarray, s: int, n: int) -> float:
    """numpy's sum of a[s:s + n] for n <= 128: eight running sums (one running sum below 8)."""
    if n < 8:
        r = 0.0
        for i in range(s, s + n):
            r += a[i]
        return r
    r0, r1, r2, r3 = a[s], a[s + 1], a[s + 2], a[s + 3]
    r4, r5, r6, r7 = a[s + 4], a[s + 5], a[s + 6], a[s + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[s + i]
        r1 += a[s + i + 1]
        r2 += a[s + i + 2]
        r3 += a[s + i + 3]
        r4 += a[s + i + 4]
        r5 += a[s + i + 5]
        r6 += a[s + i + 6]
        r7 += a[s + i + 7]
        i += 8
    r = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        r += a[s + i]
        i += 1
    return r


@numba.njit(cache=True)
def _np_sum(a: np.ndarray) -> float:
    """numpy's sum of the contiguous 1-D a to the last bit: its pairwise summation (blocks of up to 128 by
    :func:`_np_block`, longer runs split in halves, multiples of 8, left + right). The recursion runs on an
    explicit stack (a recursive cached numba function does not load from numba's cache)."""
    n = a.shape[0]
    if n <= 128:
        return _np_block(a, 0, n)
    start = np.empty(64, dtype=np.int64)
    size = np.empty(64, dtype=np.int64)
    state = np.zeros(64, dtype=np.int64)
    left = np.empty(64)
    top = 0
    start[0] = 0
    size[0] = n
    ret = 0.0
    while top >= 0:
        m = size[top]
        if m <= 128:
            ret = _np_block(a, start[top], m)
            top -= 1
            continue
        m2 = m // 2
        m2 -= m2 % 8
        if state[top] == 0:  # the left half next
            state[top] = 1
            top += 1
            start[top], size[top], state[top] = start[top - 1], m2, 0
        elif state[top] == 1:  # the left half's sum is in ret: the right half next
            left[top] = ret
            state[top] = 2
            top += 1
            start[top], size[top], state[top] = start[top - 1] + m2, m - m2, 0
        else:
            ret = left[top] + ret
            top -= 1
    return ret


@numba.njit(cache=True)
def np_mean(a: np.ndarray) -> float:
    """``a.mean()`` of a contiguous 1-D array, numpy's floats."""
    return _np_sum(a) / a.shape[0]


@numba.njit(cache=True)
def np_std(a: np.ndarray) -> float:
    """``a.std()`` of a contiguous 1-D array, numpy's floats (mean, squared deviations, their mean, root)."""
    n = a.shape[0]
    m = _np_sum(a) / n
    dev = np.empty(n)
    for i in range(n):
        t = a[i] - m
        dev[i] = t * t
    return math.sqrt(_np_sum(dev) / n)


@numba.njit(cache=True)
def interval_inflation(d: np.ndarray, yk: np.ndarray, gk: np.ndarray, var: float, density_ref: float,
                       density_gain: float, cap_var: float) -> float:
    """The ``honest`` interval's extra variance (m/s)^2 for neighbours at distances d (shape (k,)) with
    targets yk and vehicle codes gk: (density_gain (rho - 1)_+ (std yk + sqrt var))^2 plus the between-vehicle
    variance, rho = mean d / density_ref, capped so that the total stays within cap_var unless the GP's own
    var is larger (:func:`estimator.core._interval_inflation` says why)."""
    rho = np_mean(d) / density_ref
    spread = np_std(yk) + math.sqrt(var)
    excess = rho - 1.0
    if 0.0 > excess:  # Python's max(rho - 1, 0) and min(...) below, operand order and all
        excess = 0.0
    sparse = density_gain * excess * spread
    extra = sparse * sparse + between_group_variance(yk, gk)
    room = cap_var - var
    if 0.0 > room:
        room = 0.0
    return room if room < extra else extra


@numba.njit(cache=True)
def gpr_tree_step(x, lo, hi, slo, scale, tree, Z, y, groups, k, k_max, guess, theta, fit, max_iter, feedback,
                  median, factor, honest, density_ref, density_gain, cap_var):
    """One streaming GPR estimate in a single call, the same floats as the step by step path: the selection
    of :func:`gpr_tree_neighbours` (arguments as there; ``groups``: the store's vehicle codes (n,)),
    :func:`gpr_predict` (``theta``, ``fit``, ``max_iter``), when ``feedback`` the NW mean of the same
    neighbours (:func:`estimator.nw.bandwidth`'s ``median`` rule or fixed, times ``factor``), and when
    ``honest`` the variance plus :func:`interval_inflation` (``density_ref``, ``density_gain``, ``cap_var``).
    Returns (estimate, variance, NW feedback or NaN, ellipsoid count capped at k_max + 1, points used,
    squared (k_max + 1)-th distance or -1, extrapolating, z finite, factored); a non-finite z searches nothing."""
    z, dist, idx, Zk, yk, n_ell, dcap2, extrapolating, finite = gpr_tree_neighbours(
        x, lo, hi, slo, scale, tree, Z, y, k, k_max, guess)
    if not finite:
        return math.nan, math.nan, math.nan, 0, 0, -1.0, extrapolating, False, False
    value, var, _p, factored = gpr_predict(Zk, yk, z, theta, fit, max_iter)
    m = idx.shape[0]
    fb = math.nan
    if feedback:
        h = factor * dist[m // 2] if median else factor
        fb = nw_from_distances(dist, yk, max(h, H_FLOOR))
    if honest:
        gk = np.empty(m, dtype=groups.dtype)
        for j in range(m):
            gk[j] = groups[idx[j]]
        var += interval_inflation(dist, yk, gk, var, density_ref, density_gain, cap_var)
    return value, var, fb, n_ell, m, dcap2, extrapolating, True, factored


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


load_without_refresh(*list(globals().values()))  # cached builds load without numba's registries

__all__ = [
    "HYPERPARAMETER_MODES",
    "INTERVALS",
    "Z95",
    "GPRSettings",
    "between_group_variance",
    "fit_global_hyperparameters",
    "gpr_predict",
    "gpr_tree_neighbours",
    "gpr_tree_step",
    "initial_hyperparameters",
    "interval_inflation",
]
