"""The kinematic arbiter keeps the base store's estimate unless a healed store's follows the kinematics better:
a store whose rows say false vy is never believed, a right store is taken where the base store is wrong, and the
stream and the batch rule agree."""

import numpy as np
import pandas as pd
import pytest

from velheal.estimator import KernelEstimator, ReferenceStore
from velheal.estimator.arbiter import ArbiterSettings, StoreArbiter, arbitrate, kinematic_rate


def _false_vy(store: ReferenceStore, gain: float) -> ReferenceStore:
    """The same rows with vy (and the previous-vy feature) scaled: a store whose swings are wrong."""
    rows = store.table.copy()
    for c in [c for c in rows.columns if c == "vy" or c.startswith("prev")]:
        rows[c] = gain * rows[c]
    return ReferenceStore.from_rows(rows)


@pytest.fixture(scope="module")
def wrong(store):
    return _false_vy(store, 2.5)


def _rmse(frame, log):
    return float(np.sqrt(np.mean((frame["estimate"].to_numpy() - log["vy"].to_numpy()) ** 2)))


def test_a_store_of_false_rows_is_not_believed(store, wrong, held_out_logs):
    arbiter = StoreArbiter("vy", "nw").fit(store, [wrong])
    on_base, on_wrong = KernelEstimator("vy", "nw").fit(store), KernelEstimator("vy", "nw").fit(wrong)
    for _, log, v in held_out_logs:
        base, alone, out = on_base.predict(log, v), on_wrong.predict(log, v), arbiter.predict(log, v)
        assert _rmse(alone, log) > 1.5 * _rmse(base, log)  # the planted store is much worse alone
        assert _rmse(out, log) <= 1.01 * _rmse(base, log)


def test_a_right_store_is_taken_where_the_base_store_is_wrong(store, wrong, held_out_logs):
    arbiter = StoreArbiter("vy", "nw").fit(wrong, [store])
    on_right, on_wrong = KernelEstimator("vy", "nw").fit(store), KernelEstimator("vy", "nw").fit(wrong)
    for _, log, v in held_out_logs:
        right, base, out = on_right.predict(log, v), on_wrong.predict(log, v), arbiter.predict(log, v)
        assert _rmse(out, log) < 0.7 * _rmse(base, log)
        assert _rmse(out, log) < 1.5 * _rmse(right, log)
        assert out.attrs["store_share"][store.name] > 0.5


def test_identical_stores_give_the_base_estimate_exactly(store, held_out_logs):
    _, log, v = held_out_logs[0]
    out = StoreArbiter("vy", "nw").fit(store, [store]).predict(log, v)
    base = KernelEstimator("vy", "nw").fit(store).predict(log, v)
    assert (out["store"] == 0).all()
    pd.testing.assert_series_equal(out["estimate"], base["estimate"])


@pytest.mark.parametrize(("window_s", "tau_s", "ratio"), [(0.5, 5.0, 0.6), (1.0, 2.0, 1.0), (0.025, 0.025, 0.3)])
def test_the_stream_chooses_as_the_batch_rule(store, wrong, held_out_logs, window_s, tau_s, ratio):
    settings = ArbiterSettings(window_s=window_s, tau_s=tau_s, ratio=ratio)
    arbiter = StoreArbiter("vy", "nw", settings=settings).fit(store, [wrong, _false_vy(store, 0.5)])
    _, log, v = held_out_logs[1]
    log = log.copy()
    log.loc[50:52, "ay"] = np.nan  # a gap: the windows over it do not count
    out = arbiter.predict(log, v)
    cands = [est.predict(log, v) for est in arbiter.estimators_]
    E = np.column_stack([c["estimate"] for c in cands])
    V = np.column_stack([c["valid"] for c in cands])
    chosen, ms = arbitrate(E, V, kinematic_rate(log, v.wheel_radius_m), settings)
    np.testing.assert_array_equal(chosen, out["store"].to_numpy())
    np.testing.assert_array_equal(ms[:, 0], out["kinematic_ms_base"])  # the same additions: the same bits
    np.testing.assert_array_equal(out["estimate"].to_numpy(), E[np.arange(len(E)), chosen])


def test_the_rule_reads_no_truth(store, wrong, held_out_logs):
    _, log, v = held_out_logs[0]
    arbiter = StoreArbiter("vy", "nw").fit(store, [wrong])
    changed = log.assign(vy=0.0, vx=log["vx"] + 3.0) if "vx" in log else log.assign(vy=0.0)
    a, b = arbiter.predict(log, v), arbiter.predict(changed, v)
    np.testing.assert_array_equal(a["store"].to_numpy(), b["store"].to_numpy())


@pytest.mark.parametrize(("field", "value"), [("window_s", 0.0), ("tau_s", float("nan")), ("ratio", 0.0),
                                              ("ratio", 1.5)])
def test_settings_out_of_range_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"ArbiterSettings.{field}"):
        ArbiterSettings(**{field: value})


def test_only_vy_has_a_kinematic_check():
    with pytest.raises(ValueError, match="vy"):
        StoreArbiter("vx")


def test_the_fused_filter_with_healed_stores_does_not_believe_false_rows(store, wrong, held_out_logs):
    from velheal.estimator.fused import FusedEstimator

    arbitrated = FusedEstimator("nw").fit(store, [wrong])
    base = FusedEstimator("nw").fit(store)
    alone = FusedEstimator("nw").fit(wrong)
    assert arbitrated.kernel_ is arbitrated.arbiter_.estimators_[0]
    for _, log, v in held_out_logs:
        a, b, w = (e.predict(log, v, axle_stiffness_n_per_rad=(9e4, 1e5)) for e in (arbitrated, base, alone))
        assert _rmse(w, log) > 1.2 * _rmse(b, log)  # the false rows, believed alone, move the filter
        assert _rmse(a, log) <= 1.05 * _rmse(b, log)
