"""Harsh-maneuver sweep: grid, envelope labels, execution (processes and Dask), resume, failures, loss of control."""

import dataclasses
import hashlib
import math
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from velheal.healing.sweep import (
    AIT,
    FLICK,
    RUNS_COLUMNS,
    SweepSpec,
    envelope_labels,
    envelope_share_table,
    grid,
    limit_swa_deg,
    lost_control_table,
    run_sweep,
    simulate_batch,
    sweep_settings,
    write_runs_csv,
)
from velheal.models.envelope import envelope, exceedance

# a small grid: 2 flicks + 1 acceleration in turn per friction, 6 runs in 3 batches of 2
SMALL = SweepSpec(mus=(0.4, 0.8), flick_speeds_kph=(80.0,), flick_limit_ratios=(0.8, 1.3), ait_cross_kph=(60.0,),
                  ait_slopes_mps2=(3.0,), batch_size=2)


def _hashes(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    table = run_sweep(SMALL, out, workers=2, progress=False)
    return out, table


def test_default_grid_has_320_runs_with_unique_stable_ids():
    runs = grid()
    assert len(runs) == 320
    assert sum(r.maneuver == FLICK for r in runs) == 160
    ids = [r.id for r in runs]
    assert len(set(ids)) == len(ids) and ids == [r.id for r in grid()]
    assert "flick_v080_mu0.6_l3" in ids and "ait_a1.5_mu0.6_l3" in ids


def test_steering_levels_are_relative_to_the_steady_state_limit():
    spec = SweepSpec(flick_speeds_kph=(20.0, 30.0, 40.0, 60.0, 80.0, 100.0))  # low speeds: clipped levels
    vehicle = spec.resolved_vehicle()
    runs = grid(spec)
    assert len(runs) == 375  # clipped levels equal to the one before are left out
    for r in runs:
        assert abs(r.swa_deg) * (spec.flick_counter_ratio if r.maneuver == FLICK else 1.0) <= spec.max_swa_deg + 1e-6
        if r.maneuver == FLICK and r.swa_deg < spec.max_swa_deg / spec.flick_counter_ratio - 1e-3:  # not clipped
            assert r.swa_deg == pytest.approx(r.limit_ratio * r.limit_swa_deg, abs=2e-3)
    r = next(r for r in grid(spec) if r.maneuver == AIT and r.speed_kph == 60.0 and r.mu == 0.6)
    assert r.swa_deg == pytest.approx(limit_swa_deg(vehicle, 60.0, 0.6), abs=2e-3)  # limit crossed at 60 kph
    # the limit angle falls with speed and rises with friction
    assert limit_swa_deg(vehicle, 40, 0.6) > limit_swa_deg(vehicle, 80, 0.6) < limit_swa_deg(vehicle, 80, 0.9)


def test_sample_labels_use_each_samples_own_speed_envelope():
    vehicle = SMALL.resolved_vehicle()
    rng = np.random.default_rng(0)
    frame = pd.DataFrame({"vx": rng.uniform(3, 40, 200), "beta": rng.normal(0, 0.08, 200),
                          "yaw_rate": rng.normal(0, 0.4, 200)})
    inside, exc = envelope_labels(frame, vehicle, 0.6)
    expected = [float(exceedance(envelope(vehicle, v, 0.6), b, r)) for v, b, r in frame.to_numpy()]
    np.testing.assert_allclose(exc, expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(inside, np.asarray(expected) <= 0.0)
    assert 0 < inside.sum() < len(frame)


def test_sweep_writes_a_logged_test_per_run_and_a_runs_table(small_sweep):
    out, table = small_sweep
    assert list(table.columns) == list(RUNS_COLUMNS) and len(table) == len(grid(SMALL))
    assert set(table.status) <= {"ok", "stopped"}
    on_disk = pd.read_csv(out / "runs.csv")
    assert list(on_disk.id) == [r.id for r in grid(SMALL)]
    # the table the workers handed back is the one the sidecars give when read again
    written = (out / "runs.csv").read_bytes()
    write_runs_csv(out, grid(SMALL))
    assert (out / "runs.csv").read_bytes() == written
    row = table.set_index("id").loc["flick_v080_mu0.8_l1"]
    frame = pd.read_parquet(out / "flick_v080_mu0.8_l1.parquet")
    test = tomllib.loads((out / "flick_v080_mu0.8_l1.vehicle.toml").read_text())["test"]
    assert test["source"] == "manifold" and test["mu"] == 0.8 and test["maneuver"] == "flick"
    assert test["drivetrain"] == "rwd" and test["status"] == row.status
    assert {"envelope_inside", "envelope_exceedance", "vy", "yaw_rate"} <= set(frame.columns)
    assert row.n_samples == len(frame)
    assert row.max_exceedance == pytest.approx(frame.envelope_exceedance.max())
    assert row.share_outside == pytest.approx(1.0 - frame.envelope_inside.mean())
    first = frame.t[~frame.envelope_inside].iloc[0]
    assert row.t_first_outside_s == pytest.approx(first)


def test_flick_past_the_limit_leaves_the_envelope_and_hits_a_stop(small_sweep):
    _, table = small_sweep
    hard = table[(table.maneuver == FLICK) & (table.limit_ratio > 1.0)]
    assert (hard.max_exceedance > 0).all() and (hard.status == "stopped").all()
    shares = envelope_share_table(table)
    assert set(shares.columns) >= {"maneuver", "speed_kph", "mu", "n_runs", "n_left", "share_left"}
    assert shares.n_runs.sum() == len(table)


def test_acceleration_in_turn_loses_control_on_low_friction(small_sweep):
    _, table = small_sweep
    lost = lost_control_table(table).set_index(["maneuver", "mu"])
    assert lost.loc[(AIT, 0.4), "n_lost_control"] == lost.loc[(AIT, 0.4), "n_runs"]
    ait = table[table.maneuver == AIT]
    assert (ait.stop_reason.isin(["vy_max", "yaw_rate_max"])).all()


def test_resumed_sweep_redoes_only_missing_runs_and_ends_with_identical_files(small_sweep, tmp_path):
    out, _ = small_sweep
    reference = _hashes(out)
    copy = tmp_path / "resume"
    copy.mkdir()
    for name in reference:
        (copy / name).write_bytes((out / name).read_bytes())
    for stem in ("flick_v080_mu0.4_l0", "ait_a3_mu0.8_l0"):
        (copy / f"{stem}.parquet").unlink()
        (copy / f"{stem}.vehicle.toml").unlink()
    (copy / "runs.csv").unlink()
    untouched = copy / "flick_v080_mu0.8_l1.parquet"
    mtime = untouched.stat().st_mtime_ns
    run_sweep(SMALL, copy, workers=1, progress=False)
    assert _hashes(copy) == reference
    assert untouched.stat().st_mtime_ns == mtime  # complete outputs are not rewritten


def test_dask_cluster_executor_gives_the_same_files_as_local_processes(small_sweep, tmp_path):
    from distributed import LocalCluster

    out, _ = small_sweep
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        run_sweep(SMALL, tmp_path, scheduler=cluster.scheduler_address, progress=False)
    assert _hashes(tmp_path) == _hashes(out)


def test_a_diverging_run_is_recorded_failed_and_the_sweep_goes_on(tmp_path):
    good = [r for r in grid(SMALL) if r.maneuver == FLICK][:2]
    diverging = dataclasses.replace(good[0], id="flick_diverging", speed_kph=1e9)  # absurd: the sim diverges
    nan_steer = dataclasses.replace(good[0], id="flick_nan_steer", swa_deg=math.nan)  # NaN steering profile
    impossible = dataclasses.replace(good[1], id="flick_impossible", duration_s=-1.0)  # cannot be built
    runs = [good[0], diverging, nan_steer, impossible, good[1]]
    table = run_sweep(dataclasses.replace(SMALL, batch_size=5), tmp_path, workers=1, progress=False, runs=runs)
    by_id = table.set_index("id")
    assert by_id.loc["flick_diverging", ["status", "stop_reason"]].tolist() == ["failed", "non_finite"]
    assert by_id.loc["flick_nan_steer", "status"] == "failed"
    assert by_id.loc["flick_nan_steer", "stop_reason"].startswith("invalid: non-finite")
    assert by_id.loc["flick_impossible", "status"] == "failed"
    assert by_id.loc["flick_impossible", "stop_reason"].startswith("invalid")
    for r in good:  # the batch mates were simulated properly (they move sideways, from the flick's speed)
        assert by_id.loc[r.id, "status"] in ("ok", "stopped")
        frame = pd.read_parquet(tmp_path / f"{r.id}.parquet")
        assert frame.vy.abs().max() > 0.3 and frame.vx.iloc[0] == pytest.approx(80 / 3.6, rel=1e-3)
    assert (tmp_path / "flick_diverging.vehicle.toml").is_file()  # failed runs are outputs too: not redone


def test_simulate_batch_writes_only_the_requested_outputs(tmp_path):
    runs = [r for r in grid(SMALL) if r.maneuver == FLICK][:2]
    written = simulate_batch(SMALL.resolved_vehicle(), SMALL.driver(), SMALL.stops, runs, str(tmp_path),
                             [runs[1].id])
    assert list(written) == [runs[1].id]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{runs[1].id}.parquet", f"{runs[1].id}.vehicle.toml"]
    # what it returns is the run's [test] table as its sidecar reads back (runs.csv is built from it)
    assert written[runs[1].id] == tomllib.loads((tmp_path / f"{runs[1].id}.vehicle.toml").read_text())["test"]


def test_a_banked_sweep_runs_on_its_road_and_records_it(tmp_path):
    """--bank-rad/--grade-rad: every run on that road (columns, sidecar, the accelerometer's gravity); the folder
    record of a level sweep is unchanged, a tilted one's differs (no resume across roads)."""
    bank, grade = math.radians(3.0), math.radians(1.0)
    spec = dataclasses.replace(SMALL, bank_rad=bank, grade_rad=grade)
    run = [r for r in grid(spec) if r.maneuver == FLICK][:1]
    simulate_batch(spec.resolved_vehicle(), spec.driver(), spec.stops, run, str(tmp_path), [run[0].id],
                   tilt_rad=(spec.bank_rad, spec.grade_rad))
    frame = pd.read_parquet(tmp_path / f"{run[0].id}.parquet")
    assert np.allclose(frame["bank_rad"], bank) and np.allclose(frame["grade_rad"], grade)
    straight = frame[(frame["t"] > 0.6) & (frame["t"] < 0.9)]  # before the flick, tires settled on the bank
    assert straight["ay"].mean() == pytest.approx(9.81 * math.sin(bank) * math.cos(grade), abs=0.03)
    test = tomllib.loads((tmp_path / f"{run[0].id}.vehicle.toml").read_text())["test"]
    assert test["bank_rad"] == bank and test["grade_rad"] == grade
    level = sweep_settings(SMALL, grid(SMALL))["settings"]
    assert "bank_rad" not in level
    assert sweep_settings(spec, grid(spec))["settings"]["bank_rad"] == bank
    with pytest.raises(ValueError, match="bank_rad"):
        SweepSpec(bank_rad=3.0)  # degrees for radians


# --- the folder's settings record and run verification -------------------------------------------------------

def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


def test_a_sweep_folder_records_its_settings_and_the_version(small_sweep):
    import json

    from velheal import __version__

    out, _ = small_sweep
    record = json.loads((out / "sweep.json").read_text())
    assert record["velheal_version"] == __version__
    assert record["settings"]["drivetrain"] == "rwd" and record["settings"]["traction_control"] is False
    assert record["n_runs"] == len(grid(SMALL)) and len(record["settings"]["vehicle_sidecar_sha256"]) == 64


def test_a_rerun_with_other_settings_is_refused_and_touches_nothing(small_sweep, tmp_path, capsys):
    from velheal.healing.sweep import SweepFolderError
    from velheal.pipelines.cli import main

    out, _ = small_sweep
    copy = _copy(out, tmp_path / "s")
    before = _hashes(copy)
    with pytest.raises(SweepFolderError, match="traction_control"):
        run_sweep(dataclasses.replace(SMALL, traction_control=True), copy, workers=1, progress=False)
    assert main(["sweep", "--out", str(copy), "--drivetrain", "awd", "--traction-control", "--quiet"]) == 2
    assert "other settings" in capsys.readouterr().err
    assert _hashes(copy) == before


def test_force_starts_a_folder_over_with_the_new_settings(small_sweep, tmp_path):
    import json

    out, _ = small_sweep
    copy = _copy(out, tmp_path / "s")
    (copy / "notes.txt").write_text("mine")
    other = dataclasses.replace(SMALL, traction_control=True, batch_size=1)
    one = [r for r in grid(other) if r.maneuver == FLICK][:1]
    table = run_sweep(other, copy, workers=1, progress=False, runs=one, force=True)
    assert sorted(p.name for p in copy.iterdir()) == sorted(
        [f"{one[0].id}.parquet", f"{one[0].id}.vehicle.toml", "runs.csv", "sweep.json", "notes.txt"])
    assert json.loads((copy / "sweep.json").read_text())["settings"]["traction_control"] is True
    assert table["traction_control"].tolist() == [True]


def test_a_damaged_run_is_redone_and_the_folder_ends_as_an_uninterrupted_sweep(small_sweep, tmp_path):
    out, _ = small_sweep
    reference = _hashes(out)
    copy = _copy(out, tmp_path / "s")
    truncated = copy / "flick_v080_mu0.4_l0.parquet"
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    (copy / "ait_a3_mu0.8_l0.vehicle.toml").write_text("[test\nstatus = ")  # garbage TOML
    run_sweep(SMALL, copy, workers=1, progress=False)
    assert _hashes(copy) == reference


def test_sweep_outputs_without_a_settings_record_are_refused(small_sweep, tmp_path):
    from velheal.healing.sweep import SweepFolderError

    out, _ = small_sweep
    copy = _copy(out, tmp_path / "s")
    (copy / "sweep.json").unlink()
    with pytest.raises(SweepFolderError, match="no sweep.json"):
        run_sweep(SMALL, copy, workers=1, progress=False)


def test_limit_angles_kept_on_disk_are_the_solved_ones(tmp_path, monkeypatch):
    """Two paths agree to the bit: the steering limit solved, and read back from the disk cache; a later call
    never solves; another friction is another entry."""
    from velheal.models import diskcache, steady_state
    from velheal.models.logio import load_vehicle

    monkeypatch.setattr(diskcache, "CACHE_ROOT", tmp_path)
    v = load_vehicle("chevrolet_equinox")
    solved = math.degrees(steady_state.limit_steer(v, 60 / 3.6, 0.6)) * v.steering_ratio
    assert limit_swa_deg(v, 60.0, 0.6) == solved
    assert limit_swa_deg(v, 60.0, 0.8) != solved

    def no_solving(*args, **kwargs):
        raise AssertionError("solved again although the limit was on disk")

    monkeypatch.setattr(steady_state, "limit_steer", no_solving)
    assert limit_swa_deg(v, 60.0, 0.6) == solved
    assert len(list((tmp_path / "limit-swa-deg").glob("*.txt"))) == 2
