import numpy as np

from velheal.estimator.figures import plot_importances
from velheal.estimator.importance import importance, normalise, pearson


def test_normalisation_maps_the_range_onto_unit_interval():
    X = np.array([[1.0, 5.0, 2.0], [3.0, 5.0, 4.0], [2.0, 5.0, 10.0]])
    lo, hi = X.min(axis=0), X.max(axis=0)
    expected = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.25], [0.5, 0.0, 1.0]])  # (x - min)/(max - min); constant -> 0
    assert np.array_equal(normalise(X, lo, hi), expected)


def test_pearson_importance_matches_hand_computed_values():
    y = np.array([1.0, 2.0, 3.0, 4.0])
    X = np.column_stack([y, -2 * y, [1.0, -1.0, -1.0, 1.0], [1.0, 2.0, 4.0, 3.0]])
    # |rho| = 1, 1, 0, 0.8 -> F = |rho| / 2.8 (eq. 3.13)
    assert np.allclose(importance(X, y, "pearson"), np.array([1.0, 1.0, 0.0, 0.8]) / 2.8)


def test_abs_variant_sees_sign_symmetric_dependence():
    rng = np.random.default_rng(0)
    y = rng.normal(size=4000)
    X = np.column_stack([np.abs(y) + 0.1 * rng.normal(size=4000), y])
    assert importance(X, y, "pearson")[0] < 0.05
    assert importance(X, y, "pearson_abs")[0] > 0.4
    assert importance(X, y, "spearman_abs")[0] > 0.4


def test_bar_chart_is_written(tmp_path):
    plot_importances(["a", "b"], [0.3, 0.7], title="t", path=tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_pearson_is_numpys_correlation_on_a_random_set():
    from velheal.estimator.importance import pearson

    rng = np.random.default_rng(0)
    X = rng.normal(size=(500, 4)) @ rng.normal(size=(4, 4))
    y = X @ rng.normal(size=4) + rng.normal(size=500)
    X_before = X.copy()
    expected = [np.corrcoef(X[:, j], y)[0, 1] for j in range(4)]
    np.testing.assert_allclose(pearson(X, y), expected, rtol=1e-12)
    np.testing.assert_array_equal(X, X_before)  # the caller's X is not squared in place


def test_pearson_does_not_follow_the_blas_thread_count():
    """The scores go into every store's manifest: one BLAS thread or two, the same bytes (a threaded matrix-vector
    product sums in an order that follows its threads; 18 of these 18 scores moved in the last digit)."""
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(1)
    X = rng.normal(size=(200_000, 18))
    y = X @ rng.normal(size=18) + rng.normal(size=200_000)
    with threadpool_limits(limits=1):
        one = pearson(X, y)
    with threadpool_limits(limits=2):
        two = pearson(X, y)
    np.testing.assert_array_equal(one, two)
    np.testing.assert_allclose(one, [np.corrcoef(X[:, j], y)[0, 1] for j in range(18)], rtol=1e-12)
