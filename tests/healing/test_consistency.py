"""The kinematic check: a source of generated rows that makes the car's own logs less consistent with their IMU
kinematics is refused, one that makes them more consistent stays, and the logs' vy is never read."""

import dataclasses

import numpy as np
import pytest

from velheal.estimator import KernelEstimator, ReferenceStore
from velheal.estimator.metrics import kinematic_residual_rms
from velheal.healing.admission import AdmissionSettings
from velheal.healing.consistency import CheckSettings
from velheal.healing.constants import vehicle_constants
from velheal.healing.reference import heal, rows_of_frame
from velheal.models.logio import data_root, read_log, write_log

import pandas as pd

STEP = "lat2_step_steer_70kph"


def _log(name):
    return read_log(data_root() / "logs" / f"{name}.parquet")


@pytest.fixture(scope="module")
def base_store(tmp_path_factory):
    """Base store: the clean DLC (another car; thin where the step steer goes)."""
    t = _log("lat1_dlc_85kph_dry")
    rows = [rows_of_frame(t.frame, t.vehicle, "lat1_dlc_85kph_dry", "original", t.mu)]
    path = tmp_path_factory.mktemp("stores") / "base"
    ReferenceStore.from_rows(pd.concat(rows, ignore_index=True)).write(path)
    return path


@pytest.fixture(scope="module")
def additions(tmp_path_factory):
    """Generated logs of two sources: a regen of the step steer by a wrong car (its vy swings 2.5x as wide as
    the car's) and a manifold run of the right car's step steer."""
    folder = tmp_path_factory.mktemp("add")
    step = _log(STEP)
    write_log(folder / "wide_step.parquet", step.frame.assign(vy=2.5 * step.frame["vy"]), step.vehicle,
              test={"source": "regen"})
    write_log(folder / "step.parquet", step.frame, step.vehicle, test={"source": "manifold"})
    return folder


def _heal(base_store, additions, out, check_logs=(), **kw):
    return heal(base_store, [additions], out, admission=AdmissionSettings(rule="all"), max_added_share=0.0,
                check_logs=check_logs,
                check=CheckSettings(**kw))


def _step_rmse(store):
    test = _log(STEP)
    est = KernelEstimator("vy", "nw", speed="log").fit(store).predict(test.frame, vehicle_constants(test.vehicle))
    vy = est["estimate"].to_numpy()
    rmse = float(np.sqrt(np.nanmean((vy - test.frame["vy"].to_numpy()) ** 2)))
    f = test.frame
    return rmse, kinematic_residual_rms(vy, f["ay"], f["yaw_rate"], f["vx"])


def test_a_source_that_spoils_the_cars_log_is_refused_and_one_that_heals_it_stays(base_store, additions,
                                                                                  tmp_path):
    base = ReferenceStore.load(base_store)
    unchecked = _heal(base_store, additions, tmp_path / "unchecked")
    checked = _heal(base_store, additions, tmp_path / "checked", check_logs=[_log(STEP)])
    rep = checked.admission
    assert rep.check["refused_sources"] == ["regen"] and rep.admitted.get("regen", 0) == 0
    assert rep.admitted["manifold"] == unchecked.admission.admitted["manifold"]
    (rmse_base, kin_base), (rmse_checked, kin_checked) = _step_rmse(base), _step_rmse(checked)
    assert rmse_checked < 0.5 * rmse_base and kin_checked < kin_base  # the right car heals the step steer
    # each source's residual as the check measured it: the wide car's far above the base, its truth error too
    wide = _heal(base_store, additions, tmp_path / "wide", check_logs=[_log(STEP)], tolerance=1e6)
    wide_only = ReferenceStore.from_rows(wide.table[wide.table["source"] != "manifold"])
    rmse_wide, kin_wide = _step_rmse(wide_only)
    assert rep.check["residual_with_source_mps"]["regen"][STEP] == pytest.approx(kin_wide, abs=1e-6)
    assert kin_wide > 1.5 * kin_base and rmse_wide > 2 * rmse_base
    assert rep.check["residual_base_mps"][STEP] == pytest.approx(kin_base, abs=1e-6)


def test_check_counts_add_up_and_are_recorded(base_store, additions, tmp_path):
    store = _heal(base_store, additions, tmp_path / "h", check_logs=[_log(STEP)])
    rep = store.admission
    for src, n in rep.rows.items():
        assert n == (rep.removed_by_reduction.get(src, 0) + rep.refused_dense.get(src, 0)
                     + rep.refused_by_cap.get(src, 0) + rep.refused_by_check.get(src, 0) + rep.admitted.get(src, 0))
    assert rep.refused_by_check["regen"] == rep.rows["regen"] - rep.removed_by_reduction["regen"] \
        - rep.refused_dense.get("regen", 0) - rep.refused_by_cap.get("regen", 0) > 0
    recorded = store.manifest["inputs"][-1]["admission"]
    assert recorded["refused_by_check"] == rep.refused_by_check and recorded["check"]["logs"] == [STEP]
    assert any(line.startswith(f"kinematic check on {STEP}") for line in rep.lines())


def test_the_check_never_reads_the_logs_vy(base_store, additions, tmp_path):
    test = _log(STEP)
    scrambled = dataclasses.replace(test, frame=test.frame.assign(vy=-5.0 * test.frame["vy"] + 1.0))
    a = _heal(base_store, additions, tmp_path / "a", check_logs=[test])
    b = _heal(base_store, additions, tmp_path / "b", check_logs=[scrambled])
    pd.testing.assert_frame_equal(a.table, b.table)
    assert a.admission.as_dict() == b.admission.as_dict()


def test_without_check_logs_nothing_is_refused_by_the_check(base_store, additions, tmp_path):
    store = _heal(base_store, additions, tmp_path / "h")
    assert store.admission.refused_by_check == {} and store.admission.check is None
    with pytest.raises(ValueError, match="tolerance"):
        CheckSettings(tolerance=0.9)
