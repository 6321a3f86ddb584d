"""K-means reduction (thesis 3.5.1): keeps the sparse edges, thins the dense centre, deterministic, keeps ranges."""

import numpy as np
import pandas as pd
import pytest
from sklearn.neighbors import NearestNeighbors

from tools.reduction_data import SYNTHETIC_COLUMNS, synthetic_features
from velheal.healing.reduction import ReductionSettings, normalise, reduce, reduce_frame

N_ROWS = 20_000  # above 2000: the thesis's k = 50 rule


@pytest.fixture(scope="module")
def vehicle_like():
    frame = synthetic_features(N_ROWS, seed=2)
    x, _ = normalise(frame, SYNTHETIC_COLUMNS)
    return frame, x, reduce(x, ReductionSettings(seed=0))


def test_sparsest_decile_survives_while_dense_centre_is_thinned(vehicle_like):
    frame, x, keep = vehicle_like
    kept = np.zeros(len(x), dtype=bool)
    kept[keep] = True
    dist, _ = NearestNeighbors(n_neighbors=11).fit(x).kneighbors(x)  # 10 neighbours besides the point itself
    sparse = dist[:, -1] >= np.quantile(dist[:, -1], 0.9)  # lowest k-NN density decile
    dense = ((frame.vy.abs() < 1 / 3.6) & (frame.delta.abs() < np.radians(1.0))).to_numpy()
    assert dense.mean() > 0.4  # the data set really has a huge dense centre (thesis fig. 3.1: about half)
    assert kept[sparse].mean() >= 0.95
    assert kept[dense].mean() <= 0.10
    assert len(keep) < 0.7 * len(x)


def test_same_input_and_seed_keep_the_same_rows():
    x, _ = normalise(synthetic_features(5000, seed=4), SYNTHETIC_COLUMNS)
    a = reduce(x, ReductionSettings(seed=3))
    b = reduce(x.copy(), ReductionSettings(seed=3))
    np.testing.assert_array_equal(a, b)


def test_kept_rows_are_sorted_unique_indices_into_the_input(vehicle_like):
    _, x, keep = vehicle_like
    assert np.all(np.diff(keep) > 0)
    assert keep[0] >= 0 and keep[-1] < len(x)


def test_reduced_frame_keeps_the_range_of_every_column():
    frame = synthetic_features(8000, seed=5)
    reduced = reduce_frame(frame, SYNTHETIC_COLUMNS)
    assert len(reduced) < len(frame)
    for c in SYNTHETIC_COLUMNS:
        assert reduced[c].min() == frame[c].min() and reduced[c].max() == frame[c].max(), c


@pytest.mark.parametrize("n_points, k", [  # columns: set size, clusters
    (40, 2), (100, 2), (1000, 25), (2000, 50), (2001, 50), (300_000, 50)])
def test_cluster_count_rule_is_50_above_2000_points_and_n_over_40_below(n_points, k):
    assert ReductionSettings().clusters_for(n_points) == k


def test_small_sets_use_the_small_rule_and_tiny_sets_are_kept_whole():
    rng = np.random.default_rng(0)
    blob = np.vstack([rng.normal(0.0, 0.01, (450, 3)), rng.uniform(-1, 1, (50, 3))])  # dense blob + spread
    keep = reduce(blob)
    assert 50 <= len(keep) < 400  # threshold 500 // 12 = 41 per cluster: the blob is thinned
    assert np.isin(np.arange(450, 500), keep).mean() >= 0.8  # most spread points survive (measured 0.88)
    np.testing.assert_array_equal(reduce(rng.normal(size=(3, 2))), np.arange(3))


def test_reduce_refuses_non_finite_features():
    with pytest.raises(ValueError, match="finite"):
        reduce(np.array([[0.0, 1.0], [np.nan, 2.0], [1.0, 1.0], [2.0, 2.0]]))


def test_reduce_rows_keeps_the_rows_reduce_frame_keeps_in_the_store_space():
    """The store's reduction (healing.reference.reduce_rows) is reduce_frame on the store's feature and target
    columns: the same rows, in the same order."""
    from velheal.estimator import ReferenceStore
    from velheal.healing.constants import vehicle_constants
    from velheal.healing.reference import reduce_rows, reduction_columns
    from velheal.models.logio import data_root, read_log

    tests = [read_log(data_root() / "logs" / f"{n}.parquet") for n in ("lat1_dlc_85kph_dry", "lon2_dlc_mu06")]
    rows = pd.concat([ReferenceStore.rows_of(t.frame, vehicle_constants(t.vehicle), test=t.name) for t in tests],
                     ignore_index=True)
    for settings in (ReductionSettings(seed=0), ReductionSettings(seed=3)):
        got = reduce_rows(rows, settings)
        want = reduce_frame(rows, reduction_columns(rows), settings).reset_index(drop=True)
        assert 0 < len(got) < len(rows)
        pd.testing.assert_frame_equal(got, want)
