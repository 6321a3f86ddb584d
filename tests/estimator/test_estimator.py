import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from velheal.estimator import KernelEstimator
from velheal.estimator.core import OUTPUT_COLUMNS
from velheal.estimator.validation import cross_validate

# target, method, config, overrides
CASES = [("vy", "nw", "default", {}), ("vy", "gpr", "default", {"hyperparameters": "fast"}),
         ("vy", "gpr", "thesis", {"max_iter": 15}), ("vx", "nw", "thesis", {}), ("vy", "nw", "thesis", {})]


@pytest.fixture(scope="module")
def fitted(store):
    return {i: KernelEstimator(t, m, c, **o).fit(store) for i, (t, m, c, o) in enumerate(CASES)}


@pytest.mark.parametrize("case", range(len(CASES)))
def test_streaming_equals_batch_bit_for_bit(fitted, held_out_logs, case):
    _, df, v = held_out_logs[0]
    df = df.iloc[:80]
    batch = fitted[case].predict(df, v)
    stream = fitted[case].stream(v)
    rows = pd.DataFrame([stream.step(row) for row in df.to_dict("records")], columns=list(OUTPUT_COLUMNS))
    assert list(batch.columns) == list(OUTPUT_COLUMNS)
    for col in OUTPUT_COLUMNS:
        a, b = batch[col].to_numpy(), rows[col].to_numpy()
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), col


def test_predicts_feature_log_is_each_rows_query_and_leaves_out_a_sample_it_could_not_read(fitted, held_out_logs):
    _, df, v = held_out_logs[0]
    df = df.iloc[:40].copy()
    df.loc[df.index[7], "ay"] = math.nan
    kept: dict = {}
    batch = fitted[0].predict(df, v, features=kept)
    stream = fitted[0].stream(v)
    expected = {}
    for k, row in enumerate(df.to_dict("records")):
        before = stream.last_features
        stream.step(row)
        if stream.last_features is not before:
            expected[k] = stream.last_features
    assert sorted(kept) == sorted(expected) == [k for k in range(40) if k != 7]
    for k, x in expected.items():
        np.testing.assert_array_equal(kept[k], x)
    np.testing.assert_array_equal(batch["estimate"], fitted[0].predict(df, v)["estimate"])


def test_gpr_returns_an_interval_around_its_estimate_and_nw_none(fitted, held_out_logs):
    _, df, v = held_out_logs[1]
    gpr = fitted[1].predict(df.iloc[:40], v)
    assert np.all(gpr["lower"] < gpr["estimate"]) and np.all(gpr["estimate"] < gpr["upper"])
    assert np.all(gpr["n_used"] == 30)
    assert fitted[0].predict(df.iloc[:5], v)["lower"].isna().all()


def test_non_finite_sample_is_invalid_holds_the_last_output_and_recovers(fitted, held_out_logs):
    _, df, v = held_out_logs[0]
    rows = df.iloc[:30].to_dict("records")
    clean = [r.estimate for r in map(fitted[0].stream(v).step, rows)]
    stream = fitted[0].stream(v)
    out = []
    for k, row in enumerate(rows):
        if k == 10:
            row = {**row, "ay": math.nan}
        out.append(stream.step(row))
    assert not out[10].valid and out[10].estimate == out[9].estimate
    assert all(r.valid for k, r in enumerate(out) if k != 10)
    assert out[11].estimate == pytest.approx(clean[11], abs=0.05)


CHANNELS = ["t", "swa", "omega_fl", "omega_fr", "omega_rl", "omega_rr", "ax", "ay", "yaw_rate"]


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.sampled_from(CHANNELS + ["vx"]),
                       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.none(), st.text(max_size=3),
                                 st.integers(-10**30, 10**30))))
def test_step_never_raises_and_flags_every_sample_it_cannot_estimate(fitted_default, sample):
    """Any sample gives a result; one with a channel missing, not a number or not finite is invalid with the
    input reason, holds the last valid estimate and is counted once; a valid result has no reason."""
    from velheal.estimator.core import REASON_INPUT_MISSING, REASON_INPUT_NON_FINITE

    stream, good = fitted_default
    stream.step(good)
    held = stream._last
    before = sum(stream.failures.values())
    result = stream.step(sample)
    counted = sum(stream.failures.values()) - before
    assert result.valid == (result.reason == "") and counted == (0 if result.valid else 1)
    values = [sample.get(c) for c in CHANNELS[1:]]
    if not all(isinstance(v, (int, float)) for v in values):
        assert (result.valid, result.reason) == (False, REASON_INPUT_MISSING)
    elif not all(math.isfinite(v) for v in values):
        assert (result.valid, result.reason) == (False, REASON_INPUT_NON_FINITE)
    if not result.valid:
        assert result.estimate == held.estimate and result.n_used == 0


def test_a_failing_estimate_is_counted_flagged_and_summarised(fitted, held_out_logs, monkeypatch):
    """An exception inside an estimate: the sample is invalid with the exception as its reason, holds the last
    valid estimate, the stream recovers, and predict's attrs and the estimate file's summary count it."""
    import velheal.estimator.core as core
    from velheal.pipelines.estimate import failure_summary

    _, df, v = held_out_logs[0]
    df = df.iloc[:30]
    clean = fitted[0].predict(df, v)
    real, calls = core.nw_tree_step, []

    def failing(*args):
        calls.append(1)
        if len(calls) in (10, 20):  # the 10th and 20th NW calls: vy of samples 4 and 9 (vx and vy alternate)
            raise ZeroDivisionError("planted")
        return real(*args)

    monkeypatch.setattr(core, "nw_tree_step", failing)
    out = fitted[0].predict(df, v)
    bad = np.flatnonzero(~out["valid"].to_numpy())
    assert len(bad) == 2 and (out["reason"].iloc[bad] == "ZeroDivisionError: planted").all()
    assert (out["estimate"].iloc[bad].to_numpy() == out["estimate"].iloc[bad - 1].to_numpy()).all()
    assert out.attrs["failures"] == {"ZeroDivisionError: planted": 2}
    assert (out["reason"][out["valid"]] == "").all()
    assert out["valid"].sum() == 28 and clean["valid"].all()
    assert failure_summary(out) == "2 of 30 samples invalid: ZeroDivisionError: planted (2)"
    assert failure_summary(clean) == ""


def test_a_failed_cholesky_factorisation_is_flagged_not_hidden():
    """Duplicate neighbours and zero noise make the kernel matrix singular: gpr_predict says so and answers
    the neighbours' mean and variance."""
    from velheal.estimator.gpr import gpr_predict

    Z = np.zeros((5, 2))
    y = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    mean, var, _, ok = gpr_predict(Z, y, np.zeros(2), np.array([0.0, 0.0, -np.inf]), False, 0)
    assert not ok and mean == y.mean() and var == y.var()
    mean, var, _, ok = gpr_predict(Z + np.arange(5)[:, None], y, np.zeros(2), np.array([0.0, 0.0, -2.0]), False, 0)
    assert ok


def test_the_estimator_marks_a_cholesky_fallback_invalid(fitted, held_out_logs, monkeypatch):
    import velheal.estimator.core as core

    _, df, v = held_out_logs[0]
    real = core.gpr_tree_step
    monkeypatch.setattr(core, "gpr_tree_step", lambda *a: (*real(*a)[:8], False))
    out = fitted[1].predict(df.iloc[:10], v)
    assert not out["valid"].any() and (out["reason"] == core.REASON_CHOLESKY).all()
    assert out.attrs["failures"] == {core.REASON_CHOLESKY: 10}
    assert np.isfinite(out["estimate"]).all()


@pytest.fixture(scope="module")
def fitted_default(fitted, held_out_logs):
    _, df, v = held_out_logs[0]
    return fitted[0].stream(v), df.iloc[0].to_dict()


def test_features_outside_the_store_range_are_flagged(fitted, held_out_logs):
    _, df, v = held_out_logs[0]
    hard = df.iloc[:10].copy()
    hard["ay"] += 30.0
    assert fitted[0].predict(hard, v)["extrapolating"].all()
    assert not fitted[0].predict(df.iloc[:10], v)["extrapolating"].any()


def test_recursion_guard_keeps_the_fed_back_value_in_the_store_range(fitted, held_out_logs):
    est = fitted[0]
    stream = est.stream(held_out_logs[0][2])
    lo, hi = est.y_range_
    stream._fed = hi
    stream._feed(hi + 100.0)
    assert stream._fed == hi
    stream._feed(lo - 100.0)
    assert stream._fed == pytest.approx(hi - est.settings.guard_rate_mps2 * 0.025)


def test_nw_feedback_feeds_gpr_the_nw_mean_of_its_own_neighbours(fitted, held_out_logs):
    est = fitted[1]  # default GPR (guard nw_feedback), fast hyperparameters
    _, df, v = held_out_logs[0]
    stream = est.stream(v)
    for row in df.iloc[:40].to_dict("records"):
        before = stream._fed
        result = stream.step(row)
        x = stream.last_features
        d, idx, _ = est.selector_.neighbours(est.selector_.scaled(x), est.gpr.n_neighbours, est.selection.k_max)
        yk = est.y_[idx]
        w = np.exp(-0.5 * (d**2 - d[0] ** 2) / d[len(d) // 2] ** 2)
        nw = float(w @ yk / w.sum())
        step = est.settings.guard_rate_mps2 * 0.025
        assert stream._fed == pytest.approx(min(max(nw, before - step), before + step), abs=1e-12)
        assert result.estimate != stream._fed  # the reported value stays the GPR mean


def test_nw_feedback_and_clip_rate_are_the_same_guard_for_nw(store, held_out_logs):
    _, df, v = held_out_logs[0]
    a = KernelEstimator("vy", "nw", guard="nw_feedback").fit(store).predict(df.iloc[:60], v)
    b = KernelEstimator("vy", "nw", guard="clip_rate").fit(store).predict(df.iloc[:60], v)
    assert np.array_equal(a["estimate"].to_numpy(), b["estimate"].to_numpy())


def test_honest_interval_far_from_the_store_is_capped_at_half_the_target_range(fitted):
    from velheal.estimator.core import _interval_inflation

    est = fitted[1]
    cap = (0.5 * (est.y_range_[1] - est.y_range_[0])) ** 2
    assert est.y_cap_var_ == pytest.approx(cap)
    idx = np.arange(30)
    near = _interval_inflation(est, np.full(30, 0.5 * est.density_ref_), idx, 1e-4)
    far = _interval_inflation(est, np.full(30, 1e6 * est.density_ref_), idx, 1e-4)
    assert near <= far and far + 1e-4 == pytest.approx(cap)  # grows with distance, up to the cap
    assert _interval_inflation(est, np.full(30, 1e6 * est.density_ref_), idx, 2 * cap) == 0.0  # GP wider: kept


def test_configs_select_the_thesis_or_the_default_feature_sets():
    assert KernelEstimator("vy", "nw", "thesis").feature_set.name == "thesis_vy"
    assert KernelEstimator("vy", "gpr").feature_set.name == "kinematic_vy"
    assert KernelEstimator("vx").feature_set.name == "wheels_vx"
    assert KernelEstimator("vy", "nw", r0=0.02).selection.r0 == 0.02
    with pytest.raises(ValueError, match="unknown setting"):
        KernelEstimator("vy", "nw", bandwith=1.0)


def test_cross_validation_leaves_whole_tests_out(store, monkeypatch):
    """Every estimated row belongs to a test absent from the store it is estimated from, and each test is
    missing from exactly one training store per setting."""
    import velheal.estimator.validation as validation

    fits = []

    class Recording(KernelEstimator):
        def fit(self, train):
            fits.append({"train": set(train.table["test"]), "rows": None})
            return super().fit(train)

        def estimate_features(self, X):
            fits[-1]["rows"] = np.asarray(X, dtype=float)
            return super().estimate_features(X)

    monkeypatch.setattr(validation, "KernelEstimator", Recording)
    result = cross_validate(store, "vy", "nw", grid={"bandwidth_factor": (0.5, 1.0)}, n_folds=3,
                            max_rows_per_fold=150)
    assert list(result.columns) == ["bandwidth_factor", "rmse", "rmse_fold_std"]
    assert result["rmse"].between(0.0, 0.5).all()
    test_of = dict(zip(map(bytes, store.X(KernelEstimator("vy", "nw").feature_set)), store.table["test"]))
    tests = set(store.table["test"])
    assert len(fits) == 3 * 2  # folds x settings
    for fit in fits:
        held = {test_of[bytes(x)] for x in fit["rows"]}
        assert held and not held & fit["train"]
    for combo in range(2):
        left_out = [tests - fit["train"] for fit in fits[combo::2]]
        assert all(sum(t in out for out in left_out) == 1 for t in tests)


def test_kinematic_feedback_needs_a_feature_set_with_the_speed(store, monkeypatch):
    est = KernelEstimator("vy", "nw", kinematic_feedback=0.5)
    assert est.fit(store).settings.kinematic_feedback == 0.5
    monkeypatch.setattr(type(est.feature_set), "uses_u", property(lambda self: False))  # a set without u
    with pytest.raises(ValueError, match="kinematic_feedback needs the speed u"):
        est.fit(store)
