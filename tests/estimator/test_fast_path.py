"""The one-call streaming estimates (NW: ``nw_tree_step``; GPR: ``gpr_tree_step``, its fit, NW feedback and
honest interval) against an independent slow path written here with numpy alone: brute-force selection over
every store row, the kernel mean, the GP by ``numpy.linalg``, the interval inflation, and the guard that feeds
the previous v_y back. The store and logs are the bicycle-model fixtures (vy known); the answer each estimate
must give is the slow path's. The paths sum in other orders and solve the GP by other factorisations, so they
agree to rounding times conditioning: NW and the fed-back value to 1e-12 relative (measured 1.7e-15), GPR with
well-conditioned hyperparameters (noise 0.3 std(vy)) to 1e-12 relative (measured 3e-16 m/s), GPR with the
store's fitted ones (noise near its floor, kernel matrices of condition ~1e9) to 1e-5 of the neighbours'
largest |vy| (measured 2.3e-7 of it)."""

import math

import numpy as np
import pytest

from velheal.estimator import KernelEstimator
from velheal.estimator.gpr import (
    Z95,
    _grad_one,
    _minimise,
    _nlml_grad,
    _nlml_one,
    _ray,
    _sqdist,
    initial_hyperparameters,
    np_mean,
    np_std,
)

RTOL = 1e-12
ILL_TOL = 1e-5  # GPR at the store's fitted hyperparameters: times the neighbours' largest |vy|


def _nearest(Z, z, k):
    """Brute force: the k store rows nearest to z in (distance, index) order, their distances, the count
    inside the unit ellipsoid (scaled coordinates: the unit ball)."""
    d2 = ((Z - z) ** 2).sum(axis=1)
    order = np.lexsort((np.arange(len(Z)), d2))[:k]
    return order, np.sqrt(d2[order]), int((d2 <= 1.0).sum())


def _nw(d, y, h):
    w = np.exp(-(d**2 - d[0] ** 2) / (2.0 * h * h))
    return float(w @ y / w.sum())


def _gp(Zk, yk, z, p):
    """GP mean and observation variance at z with a GLS constant mean (gpr module docstring), by numpy.linalg."""
    ell2, sf2, sn2 = np.exp(2.0 * np.asarray(p))
    Zc = Zk - z
    K = sf2 * np.exp(-0.5 * ((Zc[:, None, :] - Zc[None, :, :]) ** 2).sum(-1) / ell2) + sn2 * np.eye(len(yk))
    ks = sf2 * np.exp(-0.5 * (Zc**2).sum(1) / ell2)
    one = np.ones(len(yk))
    a1, ay, kk = np.linalg.solve(K, np.column_stack([one, yk, ks])).T
    beta = ay.sum() / a1.sum()
    mean = beta + ks @ (ay - beta * a1)
    var = sf2 - ks @ kk + (1.0 - a1 @ ks) ** 2 / a1.sum() + sn2
    return mean, max(var, sn2)


def _inflation(est, d, idx, var):
    yk, groups = est.y_[idx], est.groups_[idx]
    rho = d.mean() / est.density_ref_
    means = np.array([yk[groups == g].mean() for g in np.unique(groups)])
    counts = np.array([(groups == g).sum() for g in np.unique(groups)])
    between = (counts * (means - yk.mean()) ** 2).sum() / len(yk)
    sparse = est.gpr.density_gain * max(rho - 1.0, 0.0) * (yk.std() + math.sqrt(var))
    return min(sparse**2 + between, max(est.y_cap_var_ - var, 0.0))


def _fed_next(est, fed, value, row):
    """The guard's clip and rate limit, then the kinematic feedback's blend (u: the log's vx, ``speed="log"``)."""
    lo, hi = est.y_range_
    step = est.settings.guard_rate_mps2 * 0.025
    guarded = float(np.clip(np.clip(value, lo, hi), fed - step, fed + step))
    beta = est.settings.kinematic_feedback
    return beta * (fed + 0.025 * (row["ay"] - row["yaw_rate"] * row["vx"])) + (1.0 - beta) * guarded




@pytest.mark.parametrize("method,theta,kinematic_feedback", [
    ("nw", None, 0.0), ("nw", None, 0.5), ("gpr", "fitted", 0.0), ("gpr", "well_conditioned", 0.0),
    ("gpr", "well_conditioned", 0.5)])
def test_streaming_estimates_equal_an_independent_numpy_path(store, held_out_logs, method, theta, kinematic_feedback):
    """Every estimate, interval, count and fed-back previous v_y of a stream over two held-out logs."""
    overrides = {"hyperparameters": "fast"} if method == "gpr" else {}
    est = KernelEstimator("vy", method, speed="log", kinematic_feedback=kinematic_feedback, **overrides).fit(store)
    if theta == "well_conditioned":
        est.theta_ = np.log([1.0, est.y_.std(), 0.3 * est.y_.std()])
    sel, prev_col = est.selector_, est.feature_set.features.index("prev")
    tol = {"rel": RTOL, "abs": 1e-15}
    k_min, k_max = est.selection.k_min, est.selection.k_max
    for _, df, v in held_out_logs:
        stream = est.stream(v)
        fed = est.settings.initial_prev
        for row in df.iloc[:120].to_dict("records"):
            got = stream.step(row)
            x = stream.last_features
            assert x[prev_col] == pytest.approx(fed, rel=RTOL, abs=1e-15)
            z = (x - sel.lo) * sel.scale
            if method == "nw":
                idx, d, n_in = _nearest(sel.Z, z, k_max)
                k = min(max(n_in, k_min), k_max)
                idx, d = idx[:k], d[:k]
                want = _nw(d, est.y_[idx], max(d[k // 2], 1e-9))
                assert np.isnan(got.lower) and np.isnan(got.upper)
                fed = _fed_next(est, fed, want, row)
            else:
                k = est.gpr.n_neighbours
                idx, d, n_in = _nearest(sel.Z, z, k)
                want, var = _gp(sel.Z[idx], est.y_[idx], z, est.theta_)
                var += _inflation(est, d, idx, var)
                half = Z95 * math.sqrt(var)
                if theta == "fitted":
                    tol = {"rel": 0.0, "abs": ILL_TOL * np.abs(est.y_[idx]).max()}
                assert got.lower == pytest.approx(want - half, **tol) and got.upper == pytest.approx(want + half, **tol)
                fed = _fed_next(est, fed, _nw(d, est.y_[idx], max(d[k // 2], 1e-9)), row)
            assert got.estimate == pytest.approx(want, **tol)
            assert got.valid and got.n_used == k and got.n_ellipsoid == min(n_in, k_max + 1)
            assert got.extrapolating == bool((x < est.lo_).any() or (x > est.hi_).any())


def test_numpy_mean_and_std_are_reproduced_to_the_last_bit():
    rng = np.random.default_rng(5)
    for n in [*range(1, 140), 255, 256, 257, 1000, 4099]:
        a = rng.normal(size=n) * 10.0 ** rng.uniform(-6, 6, size=n)
        assert np_mean(a) == a.mean() and np_std(a) == a.std()


def _nlml_numpy(D2, y, p):
    """Negative log marginal likelihood with the GLS mean profiled, and its gradient in the log-hyperparameters
    (0.5 tr((K^-1 - alpha alpha^T) dK/dp)), by numpy.linalg."""
    ell2, sf2, sn2 = np.exp(2.0 * p)
    Kf = sf2 * np.exp(-0.5 * D2 / ell2)
    K = Kf + sn2 * np.eye(len(y))
    Ki = np.linalg.inv(K)
    one = np.ones(len(y))
    beta = (one @ Ki @ y) / (one @ Ki @ one)
    alpha = Ki @ (y - beta)
    f = 0.5 * (y - beta) @ alpha + 0.5 * np.linalg.slogdet(K)[1] + 0.5 * len(y) * math.log(2.0 * math.pi)
    W = Ki - np.outer(alpha, alpha)
    g = 0.5 * np.array([np.sum(W * Kf * D2 / ell2), np.sum(W * 2.0 * Kf), np.trace(W) * 2.0 * sn2])
    return f, g


def test_marginal_likelihood_and_gradient_equal_a_numpy_implementation():
    rng = np.random.default_rng(8)
    for trial in range(12):
        n, d = int(rng.integers(5, 40)), int(rng.integers(1, 15))
        Z = rng.normal(size=(n, d))
        y = np.sin(Z[:, 0]) + 0.2 * rng.normal(size=n)
        D2 = _sqdist(Z)
        p = np.array([math.log(d**0.5), rng.uniform(-1, 1), rng.uniform(-4, -1)])
        f, g = _nlml_grad(D2[None], y[None], p, True)
        f_ref, g_ref = _nlml_numpy(D2, y, p)
        assert f == pytest.approx(f_ref, rel=1e-9) and np.allclose(g, g_ref, rtol=1e-7, atol=1e-9 * np.abs(g_ref).max())


def _minimise_recomputing(D2, y, p0, lo, hi, max_iter):
    """The projected BFGS as written before the accepted trial's factors were reused: the gradient at an
    accepted point comes from a fresh :func:`_nlml_grad` (which factorises again)."""
    D2s, ys = D2[None], y[None]
    p = np.minimum(np.maximum(p0.copy(), lo), hi)
    f, g = _nlml_grad(D2s, ys, p, True)
    if not np.isfinite(f):
        return p
    B = np.eye(3)
    for _ in range(max_iter):
        step = -(B @ g)
        if g @ step >= 0.0:
            B, step = np.eye(3), -g
        t, improved = 1.0, False
        for _ls in range(30):
            q = np.minimum(np.maximum(p + t * step, lo), hi)
            fq, _ = _nlml_grad(D2s, ys, q, False)
            slope = g @ (q - p)
            if np.isfinite(fq) and fq <= f + 1e-4 * slope:
                improved = True
                break
            if slope >= 0.0 and _ray(p, step, t, q):
                break
            t *= 0.5
        if not improved:
            break
        fq, gq = _nlml_grad(D2s, ys, q, True)
        s, yk = q - p, gq - g
        sy = s @ yk
        if sy > 1e-12:
            rho, eye = 1.0 / sy, np.eye(3)
            B = (eye - rho * np.outer(s, yk)) @ B @ (eye - rho * np.outer(yk, s)) + rho * np.outer(s, s)
        converged = abs(f - fq) < 1e-9 * (1.0 + abs(f)) or np.abs(s).max() < 1e-7
        p, f, g = q, fq, gq
        if converged or np.abs(g).max() < 1e-6:
            break
    return p


def test_per_estimate_fit_reusing_the_trial_factors_equals_refactorising():
    """The per-estimate fit takes the gradient at an accepted point from that trial's factors: the fitted
    hyperparameters are those of refactorising, to the last bit, noisy and noise-free neighbourhoods alike."""
    rng = np.random.default_rng(9)
    for trial in range(20):
        Z = rng.uniform(-1.0, 1.0, size=(30, 4))
        y = np.sin(2.0 * Z[:, 0]) + 0.5 * Z[:, 1] * Z[:, 2] + (0.05 * rng.normal(size=30) if trial % 2 else 0.0)
        D2 = _sqdist(Z)
        p0, lo, hi = initial_hyperparameters(Z, y)
        assert np.array_equal(_minimise(D2[None], y[None], p0, lo, hi, 60),
                              _minimise_recomputing(D2, y, p0, lo, hi, 60))
        nl, ok, Kf, L, alpha = _nlml_one(D2, y, p0)
        g = np.zeros(3)
        _grad_one(D2, Kf, L, alpha, p0, g)
        f_ref, g_ref = _nlml_grad(D2[None], y[None], p0, True)
        assert ok and nl == f_ref and np.array_equal(g, g_ref)
