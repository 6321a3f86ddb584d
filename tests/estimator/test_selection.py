import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator.selection import EllipsoidSelector, radii, select_brute_force


def test_radius_rules_follow_their_formulas():
    F = np.array([0.5, 0.25, 0.25])
    assert np.allclose(radii(F, 0.01, "inverse_square"), 0.01 / F**2)  # eq. 3.15
    assert np.allclose(radii(F, 0.01, "square"), 0.01 * F**2)
    assert np.allclose(radii(F, 0.01, "inverse"), 0.01 / F)


# r0 (sets the regime: 20-NN fallback, inside, 400 cap), radius rule
@pytest.mark.parametrize("r0,rule", [(0.005, "inverse_square"), (0.03, "inverse_square"), (0.3, "inverse_square"),
                                     (0.3, "square"), (0.2, "inverse")])
def test_ellipsoid_and_knn_selection_equal_brute_force(r0, rule):
    rng = np.random.default_rng(1)
    X = rng.normal(size=(5000, 5)) * np.array([1.0, 10.0, 0.1, 3.0, 1.0])
    lo, hi = X.min(axis=0), X.max(axis=0)
    r = radii(np.array([0.4, 0.2, 0.2, 0.1, 0.1]), r0, rule)
    sel = EllipsoidSelector(X, lo, hi, r)
    Xn = (X - lo) / (hi - lo)
    for q in rng.normal(size=(60, 5)) * np.array([1.0, 10.0, 0.1, 3.0, 1.0]):
        _d, idx, n_ell = sel.select(sel.scaled(q), 20, 400, exact_count=True)
        ref_idx, ref_n = select_brute_force(Xn, (q - lo) / (hi - lo), r, 20, 400)
        assert n_ell == ref_n
        assert np.array_equal(idx, ref_idx)
        _, _, capped = sel.select(sel.scaled(q), 20, 400)
        assert capped == min(ref_n, 401)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.01, 2.0), st.integers(1, 30), st.integers(30, 80))
def test_selection_equals_brute_force_for_any_data(seed, r0, k_min, k_max):
    rng = np.random.default_rng(seed)
    X = rng.uniform(size=(300, 3))
    r = np.full(3, r0 / 3)
    sel = EllipsoidSelector(X, X.min(axis=0), X.max(axis=0), r)
    q = rng.uniform(size=3)
    _, idx, n_ell = sel.select(sel.scaled(q), k_min, k_max, exact_count=True)
    ref_idx, ref_n = select_brute_force((X - X.min(axis=0)) / (X.max(axis=0) - X.min(axis=0)),
                                        (q - X.min(axis=0)) / (X.max(axis=0) - X.min(axis=0)), r, k_min, k_max)
    assert n_ell == ref_n and np.array_equal(idx, ref_idx)
