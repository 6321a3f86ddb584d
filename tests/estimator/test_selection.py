import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from velheal.estimator.selection import EllipsoidSelector, radii, select_brute_force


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


def _exhaustive_order(Z, z):
    d2 = ((Z - z) ** 2).sum(axis=1)
    return np.lexsort((np.arange(len(Z)), d2)), d2


@pytest.mark.parametrize("seed", range(4))
def test_rotated_tree_equals_exhaustive_with_duplicates_and_near_ties(seed):
    """Correlated columns (a rotated tree's case), exact duplicates and points 1 ulp apart in distance."""
    from velheal.estimator.selection import MODE_NEIGHBOURS, MODE_SELECT, StreamSelector

    rng = np.random.default_rng(seed)
    base = rng.normal(size=(3000, 3))
    X = np.c_[base, base @ rng.normal(size=(3, 5)) + 1e-3 * rng.normal(size=(3000, 5))]
    X[rng.integers(0, 3000, 200)] = X[rng.integers(0, 3000, 200)]
    lo, hi = X.min(axis=0), X.max(axis=0)
    sel = EllipsoidSelector(X, lo, hi, radii(rng.uniform(0.1, 0.6, size=8), float(rng.uniform(0.02, 0.3))))
    queries = [sel.Z[int(rng.integers(3000))] + rng.normal(size=8) * s for s in (0.0, 0.01, 0.1, 1.0)]
    z0 = sel.Z[int(rng.integers(3000))]
    far = np.array([np.nextafter(1.0, 2.0), 1.0, np.nextafter(1.0, 0.0)])
    for j in range(3):  # points on, just inside and just outside the unit sphere around z0
        e = np.zeros(8)
        e[j] = far[j]
        sel.Z[j] = z0 + e
    sel._rotated = None
    queries.append(z0)
    stream = StreamSelector(sel)
    for z in queries:
        for k_min, k_max in ((1, 3), (5, 40), (20, 400), (60, 80)):
            got = sel.select(z, k_min, k_max)
            ref = sel.exhaustive(z, MODE_SELECT, k_min, k_max)
            assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]) and got[2] == ref[2]
            s = stream.select(z, k_min, k_max)
            assert np.array_equal(s[1], ref[1]) and np.array_equal(s[0], ref[0]) and s[2] == ref[2]
            order, _ = _exhaustive_order(sel.Z, z)
            assert np.array_equal(got[1], order[:len(got[1])])
            g = sel.neighbours(z, k_min, k_max)
            gref = sel.exhaustive(z, MODE_NEIGHBOURS, k_min, k_max)
            assert np.array_equal(g[1], gref[1]) and np.array_equal(g[0], gref[0]) and g[2] == gref[2]


def test_rotated_tree_guess_does_not_change_the_answer():
    from velheal.estimator.selection import MODE_SELECT

    rng = np.random.default_rng(5)
    X = rng.normal(size=(4000, 6)) @ rng.normal(size=(6, 6))
    sel = EllipsoidSelector(X, X.min(axis=0), X.max(axis=0), np.full(6, 0.2))
    for z in sel.Z[rng.integers(0, 4000, 20)] + 0.05:
        ref = sel.query(z, MODE_SELECT, 20, 100)
        for guess in (-1.0, 0.0, 1e-6, 0.01, 0.5, 0.999, float("inf")):
            got = sel.query(z, MODE_SELECT, 20, 100, guess=guess)
            assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]) and got[2:] == ref[2:]


def test_non_finite_query_raises_value_error():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(200, 3))
    sel = EllipsoidSelector(X, X.min(axis=0), X.max(axis=0), np.full(3, 0.3))
    with pytest.raises(ValueError):
        sel.select(np.array([np.nan, 0.0, 0.0]), 5, 20)


@pytest.mark.parametrize("n,d", [(1, 1), (7, 3), (16, 4), (17, 5), (33, 2), (250, 8), (1000, 15)])
def test_rotated_tree_blocks_equal_exhaustive_for_any_shape(n, d):
    """Partial last leaf block, a single block, fewer than four axes (no vectorised group of four)."""
    from velheal.estimator.selection import MODE_NEIGHBOURS, MODE_SELECT

    rng = np.random.default_rng(n * 100 + d)
    X = rng.normal(size=(n, d)) @ rng.normal(size=(d, d))
    sel = EllipsoidSelector(X, X.min(axis=0), X.max(axis=0), np.full(d, 0.3))
    for z in list(sel.Z[rng.integers(0, n, 5)] + 0.05 * rng.normal(size=(5, d))) + [sel.Z[0] + 3.0]:
        for k_min, k_max in ((1, 3), (5, 12), (20, 60)):
            for mode in (MODE_SELECT, MODE_NEIGHBOURS):
                got = sel.query(z, mode, k_min, k_max)
                ref = sel.exhaustive(z, mode, k_min, k_max)
                assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]) and got[2] == ref[2]


@pytest.mark.parametrize("rule,factor", [("median", 1.0), ("median", 0.7), ("fixed", 0.3)])
def test_one_call_nw_step_equals_the_step_by_step_path(rule, factor):
    from velheal.estimator.nw import NWSettings, bandwidth, nw_from_distances, nw_tree_step
    from velheal.estimator.selection import NO_GUESS, UPPER2

    rng = np.random.default_rng(3)
    X = rng.normal(size=(3000, 6)) @ rng.normal(size=(6, 6))
    y = rng.normal(size=3000)
    lo, hi = X.min(axis=0), X.max(axis=0)
    sel = EllipsoidSelector(X, lo, hi, np.full(6, 0.15))
    nw = NWSettings(rule, factor)
    tree = sel.rotated().arrays
    for x in list(X[rng.integers(0, 3000, 15)] + 0.1 * rng.normal(size=(15, 6))) + [hi + 1.0]:
        z = sel.scaled(x)
        d, idx, n_ell = sel.select(z, 20, 400)
        want = nw_from_distances(d, y[idx], bandwidth(d, nw))
        for guess in (NO_GUESS, 0.5 * UPPER2, float("inf")):
            got = nw_tree_step(x, lo, hi, sel.lo, sel.scale, tree, y, 20, 400, guess, rule == "median", factor)
            assert got[0] == want and got[1:3] == (n_ell, len(idx)) and got[5]
            assert got[3] == bool((x < lo).any() or (x > hi).any())
    bad = nw_tree_step(np.full(6, np.nan), lo, hi, sel.lo, sel.scale, tree, y, 20, 400, NO_GUESS, True, 1.0)
    assert not bad[5]


def test_guessed_tree_search_resumes_or_restarts_exactly():
    """A guess that holds fewer than k_max + 1 points resumes the search at the unit ball; one whose side
    buffer overflows restarts without the guess (the 12-D store makes _knn report the overflow)."""
    from velheal.estimator.selection import MODE_SELECT, SIDE, UPPER2, Point, Scratch, TreeArrays, _knn

    rng = np.random.default_rng(7)
    X = rng.uniform(size=(12000, 12))
    sel = EllipsoidSelector(X, X.min(axis=0), X.max(axis=0), np.full(12, 1.5))
    z = np.ascontiguousarray(sel.Z[0])
    t = TreeArrays(*sel.rotated().arrays)
    zr = np.zeros(t.box.shape[1] // 2)
    zr[:12] = (z - t.c) @ t.V
    K = 12001
    n_nodes, leaf = len(t.child), t.blocks.shape[2]
    scratch = Scratch(np.empty(K), np.empty(K, dtype=np.int64), np.empty(n_nodes), np.empty(n_nodes, dtype=np.int64),
                      np.empty((4, leaf)), np.empty(leaf), np.empty(SIDE), np.empty(SIDE, dtype=np.int64))
    assert _knn(t, Point(z, zr, t.tol), K, 0.2, UPPER2, scratch) == -1
    for k_max, guess in ((12000, 0.2), (12000, 0.05), (300, 0.01), (300, 0.2), (40, 1e-4)):
        ref = sel.exhaustive(z, MODE_SELECT, 20, k_max)
        got = sel.query(z, MODE_SELECT, 20, k_max, guess=guess)
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]) and got[2] == ref[2]


@pytest.mark.parametrize("m", [1, 2, 63, 64, 65, 401, 1000])
def test_sort_pairs_orders_by_distance_then_index_with_ties(m):
    """Heapsort below RADIX_MIN, radix sort above: both give the (distance, index) order of np.lexsort."""
    from velheal.estimator.selection import _offer, _sort_pairs

    rng = np.random.default_rng(m)
    for values in (rng.uniform(0.0, 2.0, m), rng.choice([0.0, 0.25, np.nextafter(0.25, 1.0), 1.0, 3e-300], m)):
        idx = rng.permutation(10 * m)[:m].astype(np.int64)
        hd, hi = np.empty(m), np.empty(m, dtype=np.int64)
        size = 0
        for d2, i in zip(values, idx):
            size = _offer(hd, hi, size, m, d2, i)
        _sort_pairs(hd, hi, m)
        order = np.lexsort((idx, values))
        assert np.array_equal(hd, values[order]) and np.array_equal(hi, idx[order])


@pytest.mark.parametrize("n_same,n_other", [(300, 0), (300, 50), (100, 3000)])
def test_rotated_tree_splits_identical_points_into_blocks(n_same, n_other):
    """Exactly identical rows have zero spread on every axis; their node must still be cut into one-block
    leaves (a larger leaf was read past its block: wrong answers, then a crash)."""
    from velheal.estimator.selection import MODE_NEIGHBOURS, MODE_SELECT, TREE_LEAF

    rng = np.random.default_rng(n_same + n_other)
    X = np.r_[np.full((n_same, 3), 0.5), rng.normal(size=(n_other, 3))]
    lo, hi = X.min(axis=0), X.max(axis=0)
    sel = EllipsoidSelector(X, lo, hi, np.full(3, 0.3))
    _, _, child, start, end, *_ = sel.rotated().arrays
    assert ((end - start)[child < 0] <= TREE_LEAF).all()
    for z in (sel.Z[0], sel.Z[-1], sel.Z[0] + 0.01):
        for mode in (MODE_SELECT, MODE_NEIGHBOURS):
            got = sel.query(z, mode, 20, 400)
            ref = sel.exhaustive(z, mode, 20, 400)
            assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]) and got[2] == ref[2]


@pytest.mark.parametrize("n,d,ties", [(1, 2, False), (33, 3, False), (1000, 15, False), (2000, 4, True)])
def test_rotated_tree_nodes_partition_their_points_and_boxes_hold_them(n, d, ties):
    """What the best-first search assumes of the compiled build: perm is a permutation; a node's two children
    split its positions at a whole leaf block; leaves hold at most one block, all but the last a full one; every
    box holds the rotated points of its node (the search prunes on it)."""
    from velheal.estimator.selection import TREE_LEAF, RotatedTree

    rng = np.random.default_rng(n + d)
    Z = rng.normal(size=(n, d))
    if ties:
        Z = np.round(Z, 1)  # many equal coordinates: cuts through runs of equal values
    tree = RotatedTree(Z)
    blocks, perm, child, start, end, box, c, V, _ = tree.arrays
    assert np.array_equal(np.sort(perm), np.arange(n))
    inner = np.flatnonzero(child >= 0)
    assert (start[child[inner]] == start[inner]).all() and (end[child[inner] + 1] == end[inner]).all()
    assert (end[child[inner]] == start[child[inner] + 1]).all() and ((end[child[inner]] - start[inner]) % TREE_LEAF == 0).all()
    leaves = np.flatnonzero(child < 0)
    size = end[leaves] - start[leaves]
    assert (size <= TREE_LEAF).all() and (size[start[leaves] + TREE_LEAF <= n - 1] == TREE_LEAF).all()
    Zr = (Z - c) @ V
    dp = box.shape[1] // 2
    for k in range(len(start)):
        P = Zr[perm[start[k]:end[k]]]
        assert (P >= box[k, :d]).all() and (P <= box[k, dp:dp + d]).all()
    assert np.array_equal(blocks.transpose(0, 2, 1).reshape(-1, d)[:n], Z[perm])


@pytest.mark.parametrize("n,levels", [(1, 0), (2, 0), (7, 2), (100, 0), (1000, 3), (1001, 1000)])
def test_tree_build_quickselect_equals_the_sorted_value(n, levels):
    """The tree build's cut value: the k-th smallest for every k, with runs of equal values (levels > 0)."""
    from velheal.estimator.selection import _kth_smallest

    rng = np.random.default_rng(n + levels)
    vals = rng.integers(0, levels, n).astype(float) if levels else rng.normal(size=n)
    scratch = np.empty(n)
    ref = np.sort(vals)
    for k in sorted({0, n // 3, n // 2, n - 1}):
        assert _kth_smallest(vals, n, k, scratch) == ref[k]
