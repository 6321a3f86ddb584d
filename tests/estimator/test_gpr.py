import numpy as np
import pytest
from scipy.spatial import cKDTree
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from velheal.estimator.gpr import (
    Z95,
    _minimise,
    _nlml_grad,
    _sqdist,
    fit_global_hyperparameters,
    gpr_predict,
    initial_hyperparameters,
)


def gp_draw(n, ell=0.3, sf=1.0, sn=0.1, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(size=(n, 2))
    D2 = ((X[:, None, :] - X[None, :, :]) ** 2).sum(-1)
    K = sf**2 * np.exp(-0.5 * D2 / ell**2) + 1e-8 * np.eye(n)
    f = np.linalg.cholesky(K) @ rng.normal(size=n)
    return X, f + sn * rng.normal(size=n)


@pytest.mark.parametrize("mode", ["per_estimate", "fast"])
def test_gpr_95_percent_interval_covers_95_percent_of_gp_data(mode):
    X, y = gp_draw(2400, seed=1)
    ref, test = np.arange(1800), np.arange(1800, 2400)
    tree = cKDTree(X[ref])
    theta = np.zeros(3)
    if mode == "fast":
        probe = np.arange(0, 1800, 15)
        _, nb = tree.query(X[probe], 31)
        nb = nb[:, 1:]
        theta = fit_global_hyperparameters(X[ref][nb] - X[probe][:, None, :], y[ref][nb])
    hits = []
    for q in test:
        _, idx = tree.query(X[q], 30)
        mean, var, _, ok = gpr_predict(X[ref][idx], y[ref][idx], X[q], theta, mode == "per_estimate", 60)
        assert ok
        hits.append(abs(y[q] - mean) <= Z95 * np.sqrt(var))
    assert np.mean(hits) == pytest.approx(0.95, abs=0.03)


def test_gpr_mean_and_variance_equal_scikit_learn_at_fixed_hyperparameters():
    X, y = gp_draw(30, seed=2)
    ell, sf, sn = 0.4, 1.3, 0.2
    p = np.log([ell, sf, sn])
    q = np.array([0.4, 0.6])
    mean, var, _, ok = gpr_predict(X, y, q, p, False, 0)
    assert ok
    ym = np.linalg.solve(np.eye(30) * 0 + sf**2 * np.exp(-0.5 * _sqdist(X) / ell**2) + sn**2 * np.eye(30), np.ones(30))
    beta = (ym @ y) / ym.sum()
    kernel = ConstantKernel(sf**2, "fixed") * RBF(ell, "fixed") + WhiteKernel(sn**2, "fixed")
    gp = GaussianProcessRegressor(kernel, optimizer=None).fit(X, y - beta)
    m_ref, s_ref = gp.predict(q[None], return_std=True)
    assert mean == pytest.approx(m_ref[0] + beta, abs=1e-9)
    assert var >= s_ref[0] ** 2  # plus the variance of the fitted constant mean


def test_marginal_likelihood_gradient_matches_finite_differences():
    X, y = gp_draw(30, seed=3)
    D2, ys, p = _sqdist(X)[None], y[None], np.array([-1.0, 0.2, -2.0])
    _, g = _nlml_grad(D2, ys, p, True)
    num = [(_nlml_grad(D2, ys, p + e, False)[0] - _nlml_grad(D2, ys, p - e, False)[0]) / 2e-6 for e in np.eye(3) * 1e-6]
    assert np.allclose(g, num, rtol=1e-5)


def _minimise_every_halving(D2s, ys, p0, lo, hi, max_iter):
    """The optimiser as it was before the uphill-ray exit: every line search runs its 30 halvings. Also returns
    how many line searches met the exit's condition (a failed trial, uphill, on a ray shorter steps keep)."""
    p = np.clip(p0, lo, hi)
    f, g = _nlml_grad(D2s, ys, p, True)
    B, met = np.eye(3), 0
    for _ in range(max_iter):
        step = -(B @ g)
        if g @ step >= 0.0:
            B, step = np.eye(3), -g
        t, improved, flagged = 1.0, False, False
        for _ls in range(30):
            q = np.clip(p + t * step, lo, hi)
            fq, _ = _nlml_grad(D2s, ys, q, False)
            slope = g @ (q - p)
            if np.isfinite(fq) and fq <= f + 1e-4 * slope:
                improved = True
                break
            on_ray = all(q[i] == p[i] + t * step[i] or q[i] == p[i] for i in range(3))
            flagged |= slope >= 0.0 and on_ray
            t *= 0.5
        met += flagged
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
    return p, met


def test_uphill_ray_exit_ends_where_the_full_line_search_ends():
    """Noise-free targets drive the noise level onto its lower bound, where the projected BFGS step turns uphill:
    the early exit must reach the same marginal likelihood as running every halving (up to the rounding-level
    steps the full search accepts), and the data must reach that case (else the test checks nothing)."""
    rng = np.random.default_rng(4)
    met_total = 0
    for _ in range(40):
        X = rng.uniform(-1.0, 1.0, size=(30, 3))
        y = np.sin(2.0 * X[:, 0]) + 0.5 * X[:, 1] * X[:, 2]
        D2s, ys = _sqdist(X)[None], y[None]
        p0, lo, hi = initial_hyperparameters(X, y)
        fast = _minimise(D2s, ys, p0, lo, hi, 60)
        full, met = _minimise_every_halving(D2s, ys, p0, lo, hi, 60)
        met_total += met
        f_fast, f_full = _nlml_grad(D2s, ys, fast, False)[0], _nlml_grad(D2s, ys, full, False)[0]
        assert f_fast == pytest.approx(f_full, rel=1e-6, abs=1e-6)
        assert np.abs(fast - full).max() < 1e-3
    assert met_total >= 10
