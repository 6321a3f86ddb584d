"""Fidelity against an independent vehicle model: the shipped CommonRoad multi-body logs replayed with only
their eight vehicle numbers (and drivetrain). Targets (issue 2): yaw-rate RMS error <= 0.15 of the signal and
vy correlation >= 0.95, as medians over the nine logs (every log's figures are in benchmarks/results)."""

import numpy as np
import pytest

from velheal.models.logio import data_root, read_log
from velheal.sim.regen import replay_fidelity

LOGS = sorted(p for p in (data_root() / "logs").glob("*.parquet") if not p.name.endswith("_noisy.parquet"))


@pytest.fixture(scope="module")
def fidelity():
    return [replay_fidelity(read_log(p, require=["vx", "vy"])) for p in LOGS]


def test_nine_independent_logs_are_shipped():
    assert len(LOGS) == 9


def test_median_yaw_rate_error_and_vy_correlation_meet_the_targets(fidelity):
    assert np.median([f["yaw_rate_rel_rms_err"] for f in fidelity]) <= 0.15
    assert np.median([f["vy_corr"] for f in fidelity]) >= 0.95


def test_every_replay_runs_to_the_end_and_tracks_the_logged_speed(fidelity):
    for f in fidelity:
        assert f["status"] == "ok", f["log"]
        assert f["vx_rms_err_kph"] < 3.0, f["log"]
