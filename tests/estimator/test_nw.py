import numpy as np

from velheal.estimator.nw import NWSettings, bandwidth, nw_from_distances
from velheal.estimator.selection import EllipsoidSelector, radii


def smooth(X):
    return np.sin(2 * np.pi * X[:, 0]) + X[:, 1] ** 2


def nw_rmse(n, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(size=(n, 2))
    y = smooth(X) + 0.1 * rng.normal(size=n)
    sel = EllipsoidSelector(X, np.zeros(2), np.ones(2), radii(np.array([0.5, 0.5]), 0.05, "uniform"))
    Q = rng.uniform(0.1, 0.9, size=(300, 2))
    est = []
    for q in Q:
        d, idx, _ = sel.select(sel.scaled(q), 20, 400)
        est.append(nw_from_distances(d, y[idx], bandwidth(d, NWSettings())))
    return float(np.sqrt(np.mean((np.array(est) - smooth(Q)) ** 2)))


def test_nw_converges_to_a_smooth_function_as_data_grows():
    errors = [nw_rmse(n) for n in (300, 3000, 30000)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.03


def test_nw_of_a_constant_is_that_constant():
    d = np.array([0.0, 0.5, 1.0, 3.0])
    assert nw_from_distances(d, np.full(4, 2.5), 0.7) == 2.5
