"""The low-memory reduction (in-place compaction, block-wise passes) keeps exactly the rows of the plain algorithm."""

import numpy as np
import pytest

from tools.reduction_data import SYNTHETIC_COLUMNS, synthetic_features
from velheal.healing import reduction
from velheal.healing.reduction import ReductionSettings, normalise, reduce


def plain_reduce(x: np.ndarray, settings: ReductionSettings) -> np.ndarray:
    """The reduction as first written: a fresh copy ``x[keep]`` clustered every iteration, whole-array extremes."""
    x = np.asarray(x, dtype=float)
    n0 = len(x)
    keep = np.arange(n0)
    if n0 < 4:
        return keep
    protected = np.zeros(n0, dtype=bool)
    if settings.keep_extremes:
        protected[np.unique(np.concatenate([np.argmin(x, axis=0), np.argmax(x, axis=0)]))] = True
    seeds = np.random.SeedSequence(settings.seed).spawn(settings.max_iterations)
    k = settings.clusters_for(n0)
    threshold = max(1, n0 // k)
    for it in range(settings.max_iterations):
        n = len(keep)
        if n <= k:
            break
        labels = reduction._labels(x[keep], k, settings, seed=int(seeds[it].generate_state(1)[0] % (2 ** 31)))
        rng = np.random.default_rng(seeds[it])
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(k + 1))
        drop = []
        for c in range(k):
            members = order[bounds[c]:bounds[c + 1]]
            excess = len(members) - threshold
            if excess > 0:
                free = members[~protected[keep[members]]]
                drop.append(rng.choice(free, size=min(excess, len(free)), replace=False))
        removed = int(sum(len(d) for d in drop))
        if removed:
            mask = np.ones(n, dtype=bool)
            mask[np.concatenate(drop)] = False
            keep = keep[mask]
        if removed == 0 or removed < settings.min_removed_share * n:
            break
    return np.sort(keep)


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of 97 rows, so that every block-wise pass crosses many block boundaries."""
    monkeypatch.setattr(reduction, "CHUNK_ROWS", 97)


@pytest.mark.parametrize("n, d, seed", [(7, 2, 0), (900, 3, 1), (5000, 6, 2)])
def test_compaction_in_place_equals_the_masked_copy(small_blocks, n, d, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n + 50, d))
    mask = rng.random(n) < 0.6
    expected = x[:n][mask].copy()
    tail = x[n:].copy()
    m = reduction._compact(x, n, mask)
    assert m == mask.sum()
    np.testing.assert_array_equal(x[:m], expected)
    np.testing.assert_array_equal(x[n:], tail)  # rows past n are never touched


def test_block_wise_extremes_are_numpys_first_extremes_with_ties(small_blocks):
    rng = np.random.default_rng(3)
    x = rng.integers(0, 5, size=(1000, 4)).astype(float)  # many ties: numpy takes the first row
    x[[10, 500, 999], 2] = -1.0
    x[[300, 301], 3] = 9.0
    np.testing.assert_array_equal(reduction._first_extreme(x, np.argmin, np.less), np.argmin(x, axis=0))
    np.testing.assert_array_equal(reduction._first_extreme(x, np.argmax, np.greater), np.argmax(x, axis=0))


def test_block_wise_finite_check_finds_a_single_bad_value(small_blocks):
    x = np.zeros((1000, 3))
    assert reduction._all_finite(x)
    x[998, 1] = np.inf
    assert not reduction._all_finite(x)


@pytest.mark.parametrize("n, settings", [
    (1500, ReductionSettings(seed=1)),  # small rule, Lloyd
    (4000, ReductionSettings(seed=2)),  # k = 50, Lloyd
    (4000, ReductionSettings(seed=5, keep_extremes=False)),
    (6000, ReductionSettings(seed=3, minibatch_above=3000)),  # MiniBatchKMeans on the compacted front rows
])
def test_low_memory_reduction_keeps_the_rows_of_the_plain_one(small_blocks, n, settings):
    x, _ = normalise(synthetic_features(n, seed=n), SYNTHETIC_COLUMNS)
    expected = plain_reduce(x, settings)
    before = x.copy()
    np.testing.assert_array_equal(reduce(x, settings), expected)
    np.testing.assert_array_equal(x, before)  # the caller's array is left alone without overwrite_x
    np.testing.assert_array_equal(reduce(np.asfortranarray(x), settings), expected)  # any layout
    np.testing.assert_array_equal(reduce(x, settings, overwrite_x=True), expected)


def test_column_wise_normalisation_is_the_whole_array_formula_to_the_bit():
    frame = synthetic_features(3000, seed=9)
    frame["constant"] = 2.5
    cols = [*SYNTHETIC_COLUMNS, "constant"]
    X = frame[cols].to_numpy(dtype=float)
    lo, hi = X.min(axis=0), X.max(axis=0)
    x, bounds = normalise(frame, cols)
    assert x.flags.c_contiguous
    np.testing.assert_array_equal(x, (X - lo) / np.where(hi > lo, hi - lo, 1.0))
    assert bounds["constant"] == (2.5, 2.5) and not x[:, -1].any()
