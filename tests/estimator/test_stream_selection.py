"""The streaming selector (the rotated tree, warm-started) equals the cold tree query and the exhaustive
reference exactly, ties broken by store index."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from velheal.estimator import KernelEstimator
from velheal.estimator.selection import (
    MODE_NEIGHBOURS,
    MODE_SELECT,
    EllipsoidSelector,
    StreamSelector,
    radii,
    select_brute_force,
)


def _same(a, b):
    return np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


def _walk(rng, start, n, step):
    return start + np.cumsum(rng.normal(size=(n, start.shape[0])) * step, axis=0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.02, 1.0), st.floats(0.005, 0.5), st.integers(1, 25), st.integers(25, 90))
def test_stream_selection_equals_tree_and_brute_force_on_a_random_walk(seed, r0, step, k_min, k_max):
    rng = np.random.default_rng(seed)
    d = int(rng.integers(2, 9))
    X = rng.normal(size=(1500, d)) * rng.uniform(0.2, 3.0, size=d)
    X[rng.integers(0, 1500, 40)] = X[rng.integers(0, 1500, 40)]  # exact duplicates: ties
    lo, hi = X.min(axis=0), X.max(axis=0)
    r = radii(rng.uniform(0.05, 0.6, size=d), r0, "inverse_square")
    sel = EllipsoidSelector(X, lo, hi, r)
    stream, gpr = StreamSelector(sel), StreamSelector(sel)
    Xn = (X - lo) / (hi - lo)
    for z in _walk(rng, sel.Z[int(rng.integers(len(X)))], 60, step * sel.Z.std(axis=0)):
        got = stream.select(z, k_min, k_max)
        assert _same(got, sel.select(z, k_min, k_max))
        assert _same(got, sel.exhaustive(z, MODE_SELECT, k_min, k_max))
        x = z / sel.scale + lo
        _ref_idx, ref_n = select_brute_force(Xn, (x - lo) / (hi - lo), r, k_min, k_max)
        if not np.isclose(np.sort(((sel.Z - z) ** 2).sum(axis=1))[:k_max + 2], 1.0, rtol=1e-9).any():
            assert min(ref_n, k_max + 1) == got[2]
        k = min(k_min + 5, k_max)
        g = gpr.neighbours(z, k, k_max)
        assert _same(g, sel.neighbours(z, k, k_max))
        assert _same(g, sel.exhaustive(z, MODE_NEIGHBOURS, k, k_max))
    assert stream.queries == 60 and stream.searches == 60


def test_ties_are_broken_by_store_index():
    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [3.0, 3.0]])
    sel = EllipsoidSelector(X, X.min(axis=0), X.max(axis=0), np.array([0.5, 0.5]))
    z = sel.scaled(np.array([0.0, 0.0]))
    for k_min in (1, 2, 3, 4, 5):
        d, idx, _ = sel.select(z, k_min, 6)
        dd, ii, _ = StreamSelector(sel).select(z, k_min, 6)
        assert np.array_equal(idx, ii) and np.array_equal(d, dd)
        order = np.lexsort((np.arange(len(X)), ((sel.Z - z) ** 2).sum(axis=1)))[:len(idx)]
        assert np.array_equal(idx, order)


def test_stream_selection_on_a_real_looking_trajectory(store, held_out_logs):
    for method, k in (("nw", None), ("gpr", 30)):
        est = KernelEstimator("vy", method, speed="log").fit(store)
        sel = est.selector_
        stream = StreamSelector(sel)
        _, df, v = held_out_logs[0]
        s = est.stream(v)
        for row in df.to_dict("records"):
            s.step(row)
            z = sel.scaled(s.last_features)
            if method == "nw":
                got, ref = stream.select(z, 20, 400), sel.select(z, 20, 400)
                assert _same(got, sel.exhaustive(z, MODE_SELECT, 20, 400))
            else:
                got, ref = stream.neighbours(z, k, 400), sel.neighbours(z, k, 400)
            assert _same(got, ref)
