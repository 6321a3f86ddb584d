"""Sparse admission: generated rows enter a healed store where the base is thin, never where it is dense."""

import numpy as np
import pandas as pd
import pytest

from velheal.estimator import KernelEstimator, ReferenceStore
from velheal.estimator.selection import rotated_tree
from velheal.healing.admission import AdmissionSettings, DensitySpace, admit, kth_distance
from velheal.healing.reference import heal, rows_of_frame
from velheal.models.logio import data_root, read_log, write_log

BASE_LOGS = ("lat1_dlc_85kph_dry", "lat2_step_steer_70kph")


def _log(name):
    return read_log(data_root() / "logs" / f"{name}.parquet")


@pytest.fixture(scope="module")
def base_store(tmp_path_factory):
    """Base store: the clean DLC and step steer (normal driving at 70-85 kph)."""
    rows = []
    for name in BASE_LOGS:
        test = _log(name)
        rows.append(rows_of_frame(test.frame, test.vehicle, name, "original", test.mu))
    path = tmp_path_factory.mktemp("stores") / "base"
    ReferenceStore.from_rows(pd.concat(rows, ignore_index=True)).write(path)
    return path


@pytest.fixture(scope="module")
def additions(tmp_path_factory):
    """A folder of generated logs: the step steer again with a wrong vy (+0.5 m/s, where the base is dense and
    right) and the low-speed harsh steer on ice (where the base has nothing)."""
    folder = tmp_path_factory.mktemp("add")
    wrong = _log("lat2_step_steer_70kph")
    frame = wrong.frame.copy()
    frame["vy"] = frame["vy"] + 0.5
    write_log(folder / "wrong_step.parquet", frame, wrong.vehicle, test={"source": "regen"})
    ice = _log("lat4_harsh_steer_ice_lt20kph")
    write_log(folder / "ice.parquet", ice.frame, ice.vehicle, test={"source": "regen"})
    return folder


def _healed(base_store, additions, tmp_path, **kw):
    return heal(base_store, [additions], tmp_path / "healed", admission=AdmissionSettings(**kw))


def test_admission_counts_add_up_per_source(base_store, additions, tmp_path):
    store = _healed(base_store, additions, tmp_path)
    rep = store.admission
    for src, n in rep.rows.items():
        assert n == (rep.removed_by_reduction.get(src, 0) + rep.refused_dense.get(src, 0)
                     + rep.refused_by_cap.get(src, 0) + rep.admitted.get(src, 0))
    assert store.manifest["rows_by_source"].get("regen", 0) == rep.admitted["regen"]
    recorded = store.manifest["inputs"][-1]["admission"]
    assert recorded["admitted"] == rep.admitted and recorded["refused_dense"] == rep.refused_dense


def test_the_previous_vy_feature_does_not_count_in_density(base_store):
    space = DensitySpace.of(ReferenceStore.load(base_store), "vy")
    assert "prev" not in [space.estimator.feature_set.features[i] for i in space.axes]
    assert len(space.axes) == len(space.estimator.feature_set.features) - 1


def test_rows_where_the_base_is_dense_are_refused_and_sparse_ones_admitted(base_store, additions):
    base = ReferenceStore.load(base_store)
    test = _log("lat2_step_steer_70kph")
    frame = test.frame.copy()
    frame["vy"] += 0.5
    wrong = rows_of_frame(frame, test.vehicle, "wrong", "regen", 0.9)
    ice_test = _log("lat4_harsh_steer_ice_lt20kph")
    ice = rows_of_frame(ice_test.frame, ice_test.vehicle, "ice", "regen", 0.1)
    settings = AdmissionSettings(quantile=0.5)
    w, i = admit(base, wrong, settings), admit(base, ice, settings)
    # the wrong copy lies on the base's own rows: as dense as the base itself, so about half of it is as dense
    # as the median base row (the quantile); the ice test lies where the base has nothing
    assert w.n_admitted / len(wrong) < 0.6
    assert i.n_admitted / len(ice) > 0.95
    assert np.median(i.d_k) > 5 * np.median(w.d_k)


def test_a_higher_quantile_admits_fewer_rows(base_store, additions):
    base = ReferenceStore.load(base_store)
    test = _log("lat1_dlc_85kph_dry")
    rows = rows_of_frame(test.frame, test.vehicle, "copy", "regen", 0.9)
    counts = [admit(base, rows, AdmissionSettings(quantile=q)).n_admitted for q in (0.0, 0.5, 0.9, 1.0)]
    assert counts[0] == len(rows) or counts[0] >= counts[1]
    assert counts[0] >= counts[1] >= counts[2] >= counts[3]
    assert counts[3] == 0  # nothing is sparser than the base's sparsest own row: the copy has the same rows


def test_kth_distance_of_base_rows_skips_the_row_itself(base_store):
    space = DensitySpace.of(ReferenceStore.load(base_store), "vy")
    z = space.Z[:50]
    d_self = kth_distance(space.tree, z, 1, exclude_self=True)
    d_incl = kth_distance(space.tree, z, 1, exclude_self=False)
    np.testing.assert_array_equal(d_incl, 0.0)
    assert np.all(d_self > 0.0)


def test_kth_distance_is_cKDTrees_to_the_last_bit(base_store):
    """The density distances come from the estimator's best-first tree (fast for rows far from the base); they
    are the floats scipy's cKDTree gives, for base rows themselves (self skipped), near and far queries, and a
    k larger than the store."""
    from scipy.spatial import cKDTree

    space = DensitySpace.of(ReferenceStore.load(base_store), "vy")
    ref = cKDTree(space.Z, leafsize=32)
    rng = np.random.default_rng(3)
    probe = space.Z[rng.choice(len(space.Z), size=200, replace=False)]
    ice = _log("lat4_harsh_steer_ice_lt20kph")
    far = space.scaled(rows_of_frame(ice.frame, ice.vehicle, "ice", "regen", 0.1))
    near = probe + rng.normal(scale=0.05, size=probe.shape)
    for Z, k, self_ in ((probe, 20, True), (probe, 1, True), (near, 20, False), (far, 20, False)):
        d, _ = ref.query(Z, min(k + self_, len(space.Z)))
        expected = np.asarray(d).reshape(len(Z), -1)[:, -1]
        np.testing.assert_array_equal(kth_distance(space.tree, Z, k, exclude_self=self_), expected)
    assert np.median(kth_distance(space.tree, far, 20, exclude_self=False)) > 1.0  # far: beyond the ellipsoid
    small = np.ascontiguousarray(space.Z[:5])
    np.testing.assert_array_equal(kth_distance(DensitySpace(space.estimator, space.axes, small,
                                                            rotated_tree(small)).tree, far[:10], 20,
                                               exclude_self=False),
                                  cKDTree(small).query(far[:10], 5)[0][:, -1])


def test_healing_leaves_the_dense_region_unchanged_and_fills_the_sparse_one(base_store, additions, tmp_path):
    base = ReferenceStore.load(base_store)
    healed = _healed(base_store, additions, tmp_path, quantile=0.9)
    assert healed.admission.admitted.get("regen", 0) > 0
    # the dense region: the base rows denser than the median base row
    space = DensitySpace.of(base, "vy")
    d_k = kth_distance(space.tree, space.Z, 20, exclude_self=True)
    dense = d_k <= np.quantile(d_k, 0.5)
    fs = KernelEstimator("vy", "nw").feature_set
    X = base.X(fs)[dense]
    before = KernelEstimator("vy", "nw", speed="log").fit(base).estimate_features(X)["estimate"].to_numpy()
    after = KernelEstimator("vy", "nw", speed="log").fit(healed).estimate_features(X)["estimate"].to_numpy()
    scale = np.abs(base.y("vy")[dense]).max()
    assert np.max(np.abs(after - before)) <= 0.01 * scale
    # the sparse region is filled: the ice test's own rows are estimated from its admitted rows
    ice_test = _log("lat4_harsh_steer_ice_lt20kph")
    ice = rows_of_frame(ice_test.frame, ice_test.vehicle, "ice", "regen", 0.1)
    Xi = ice[list(fs.columns)].to_numpy(dtype=float)
    err_before = KernelEstimator("vy", "nw", speed="log").fit(base).estimate_features(Xi)["estimate"] - ice["vy"]
    err_after = KernelEstimator("vy", "nw", speed="log").fit(healed).estimate_features(Xi)["estimate"] - ice["vy"]
    assert np.sqrt(np.mean(err_after ** 2)) < 0.5 * np.sqrt(np.mean(err_before ** 2))


def test_healing_is_deterministic(base_store, additions, tmp_path):
    a = _healed(base_store, additions, tmp_path / "a")
    b = _healed(base_store, additions, tmp_path / "b")
    pd.testing.assert_frame_equal(a.table, b.table)
    assert a.admission == b.admission


def test_rule_all_admits_every_reduced_row(base_store, additions, tmp_path):
    store = _healed(base_store, additions, tmp_path, rule="all")
    assert sum(store.admission.refused_dense.values()) == 0
