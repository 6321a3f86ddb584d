"""``velheal calibrate``: the calibrated sidecar, blind to vy, read back by regen and sweep; bad input exit 2."""

import tomllib

import numpy as np
import pandas as pd
import pytest

from velheal.healing.sweep import SweepSpec
from velheal.models.logio import load_vehicle, read_log, read_sidecar, write_log
from velheal.models.sensors import SensorNoise
from velheal.models.vehicle import SIDECAR_FIELDS, Vehicle
from velheal.pipelines.calibrate import calibrated_sidecar
from velheal.pipelines.cli import main
from velheal.sim.calibrate import Calibration, ParameterResult
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, simulate


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    """A short noisy lane change of a d_class whose front axle is 20 % stiffer than the preset's."""
    v = load_vehicle("d_class")
    true = v.replace(c_alpha_front_n_per_rad=1.2 * v.c_alpha_front_n_per_rad)
    res = simulate(Run(true, M.lane_change(70, 45.0, double=False), Road.uniform(0.9),
                       sensor_noise=SensorNoise(), seed=5))
    d = tmp_path_factory.mktemp("logs")
    return write_log(d / "slc70.parquet", res.frame, v, test={"mu": 0.9}), true


def _calibrate(log, out, *extra):
    return main(["calibrate", str(log), "--vehicle", "d_class", "--out", str(out), "--quiet",
                 "--max-evaluations", "4", *extra])


@pytest.fixture(scope="module")
def calibrated(planted, tmp_path_factory):
    log, _ = planted
    out = tmp_path_factory.mktemp("cal") / "car.vehicle.toml"
    assert _calibrate(log, out) == 0
    return out


def test_the_calibrated_sidecar_holds_fitted_values_and_how_they_were_found(calibrated, planted):
    _, true = planted
    doc = tomllib.loads(calibrated.read_text())
    cal = doc["calibration"]
    assert cal["logs"] == ["slc70.parquet"]
    assert "vy" not in cal["channels"] and set(cal["channels"]) >= {"yaw_rate", "ay", "ax", "omega_fl"}
    front = cal["parameters"]["c_alpha_front_n_per_rad"]
    prior = load_vehicle("d_class")
    assert front["prior"] == pytest.approx(prior.c_alpha_front_n_per_rad, rel=1e-5)
    assert front["identifiable"] and front["sigma"] > 0
    assert doc["simulator"]["c_alpha_front_n_per_rad"] == front["value"]
    assert front["value"] == pytest.approx(true.c_alpha_front_n_per_rad, rel=0.1)
    mu = cal["parameters"]["mu"]
    assert "lower_bound" in mu
    for p in cal["parameters"].values():
        assert p["identifiable"] == ("sigma" in p)
        if not p["identifiable"]:
            assert p["value"] == p["prior"]
    for c in cal["channels"]:
        assert cal["residuals"][c]["before"] >= 0 and cal["residuals"][c]["after"] >= 0
    assert cal["residuals"]["yaw_rate"]["after"] < cal["residuals"]["yaw_rate"]["before"]
    # the eight numbers are the prior car's (nothing fitted among them here), never repeated in [simulator]
    assert doc["mass_kg"] == prior.mass_kg and doc["name"] == prior.name
    assert not set(doc["simulator"]) & {"name", *SIDECAR_FIELDS}


def test_the_sidecar_lists_the_fits_tried_and_the_one_kept_first(calibrated):
    fits = tomllib.loads(calibrated.read_text())["calibration"]["fits"]
    assert sorted(f["held"] for f in fits) == ["", "c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad"]
    scores = [f["replay_kinematic_residual_mps"] for f in fits]
    assert scores[0] == min(scores) and all(s >= 0 for s in scores)


def test_the_command_line_offers_the_choices_the_library_knows():
    """The parser lists its choices literally (it imports no simulator); they are the library's."""
    from velheal.pipelines.calibrate import SELECT
    from velheal.pipelines.cli import build_parser
    from velheal.sim.calibrate import AT_BOUND

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["calibrate"]
    choices = {a.dest: tuple(a.choices) for a in sub._actions if a.choices}
    assert choices["select"] == SELECT and choices["at_bound"] == AT_BOUND


def test_the_replay_kinematic_residual_prefers_the_true_car_and_never_reads_vy(planted):
    """The true car's replay obeys the noisy log's kinematics to within its sensors' errors; a car whose rear
    axle is 40 % softer (vy too wide) or twice as stiff (too narrow) does not; the log's vy is never read."""
    from velheal.pipelines.calibrate import replay_kinematic_residual
    from velheal.sim.calibrate import replay_runs, used_frame
    from velheal.sim.simulator import DriverSettings

    log, true = planted
    frame = used_frame(read_log(log))
    assert "vy" not in frame.columns

    def score(car):
        (res,) = simulate(replay_runs(car, 0.9, [frame], ["slc70"], DriverSettings()))
        return replay_kinematic_residual([(frame, res.frame)])

    right = score(true)
    c_r = true.c_alpha_rear_n_per_rad
    assert right < 0.02  # m/s over 1 s windows: the accelerometer's noise and bias, integrated
    for wrong in (true.replace(c_alpha_rear_n_per_rad=0.6 * c_r), true.replace(c_alpha_rear_n_per_rad=2.0 * c_r)):
        assert score(wrong) > 2.0 * right


def test_a_fitted_one_of_the_eight_numbers_is_written_in_its_top_level_place():
    prior = load_vehicle("d_class")
    fitted = 1.1 * prior.yaw_inertia_kgm2
    params = [ParameterResult("yaw_inertia_kgm2", prior.yaw_inertia_kgm2, fitted, True, 20.0),
              ParameterResult("mu", 0.9, 0.62, True, 0.01, lower_bound=0.6),
              ParameterResult("cg_height_m", prior.cg_height_m, prior.cg_height_m, False, reason="not excited")]
    cal = Calibration(prior.replace(yaw_inertia_kgm2=fitted, mu=0.62), 0.62, params, dict.fromkeys(["ay"], 0.2),
                      dict.fromkeys(["ay"], 0.1), ["x.parquet"], ("ay",))
    doc = calibrated_sidecar(cal, prior, {})
    assert doc["yaw_inertia_kgm2"] == pytest.approx(fitted) and doc["simulator"]["mu"] == 0.62
    assert "yaw_inertia_kgm2" not in doc["simulator"] and "cg_height_m" not in doc["simulator"]
    assert doc["calibration"]["parameters"]["yaw_inertia_kgm2"]["prior"] == pytest.approx(prior.yaw_inertia_kgm2)
    car = Vehicle.from_mapping({**{k: doc[k] for k in ("name", *SIDECAR_FIELDS)}, **doc["simulator"]})
    assert car.yaw_inertia_kgm2 == pytest.approx(fitted) and car.mu == 0.62


def test_changing_vy_or_the_workers_leaves_the_output_byte_identical(planted, tmp_path):
    log, _ = planted
    frame = pd.read_parquet(log)
    other = tmp_path / "slc70.parquet"
    vehicle = read_log(log).vehicle
    changed = frame.assign(vy=frame["vy"] * -3.0 + 0.7, beta=0.0)
    write_log(other, changed, vehicle, test={"mu": 0.9})
    assert not np.allclose(pd.read_parquet(other)["vy"], frame["vy"])
    a, b = tmp_path / "a.vehicle.toml", tmp_path / "b.vehicle.toml"
    assert _calibrate(log, a, "--workers", "1") == 0
    assert _calibrate(other, b, "--workers", "2") == 0  # the replays in two threads: the same file
    assert a.read_bytes() == b.read_bytes()


def test_regen_and_sweep_take_the_calibrated_car(calibrated, planted, tmp_path):
    log, _ = planted
    car = load_vehicle(str(calibrated))
    fitted = tomllib.loads(calibrated.read_text())["simulator"]["c_alpha_front_n_per_rad"]
    assert car.c_alpha_front_n_per_rad == fitted
    assert SweepSpec(vehicle=str(calibrated), drivetrain=None).resolved_vehicle() == car
    assert SweepSpec(vehicle=str(calibrated)).resolved_vehicle().c_alpha_front_n_per_rad == fitted
    a, b = tmp_path / "own", tmp_path / "calibrated"
    assert main(["regen", str(log), "--mu", "0.9", "--out", str(a), "--quiet"]) == 0
    assert main(["regen", str(log), "--mu", "0.9", "--out", str(b), "--quiet", "--vehicle", str(calibrated)]) == 0
    own, cal = read_log(a / "slc70_mu0.9.parquet"), read_log(b / "slc70_mu0.9.parquet")
    assert cal.vehicle.c_alpha_front_n_per_rad == fitted != own.vehicle.c_alpha_front_n_per_rad
    truth = read_log(log).frame
    err = lambda t: float(np.sqrt(np.mean((t.frame.yaw_rate.to_numpy() - truth.yaw_rate.to_numpy()) ** 2)))
    assert err(cal) < err(own)


def test_a_calibrated_value_out_of_bounds_is_refused_with_the_key_named(calibrated, planted, tmp_path, capsys):
    log, _ = planted
    bad = tmp_path / "bad.vehicle.toml"
    bad.write_text(calibrated.read_text().replace("[simulator]\n", "[simulator]\nmu = 7.0\n", 1))
    capsys.readouterr()
    assert main(["regen", str(log), "--mu", "0.9", "--out", str(tmp_path / "r"), "--vehicle", str(bad)]) == 2
    assert "'mu'" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_bad_input_is_refused_with_exit_2_and_nothing_written(planted, tmp_path, capsys):
    log, _ = planted
    out = tmp_path / "car.vehicle.toml"
    assert main(["calibrate", str(tmp_path / "missing.parquet"), "--vehicle", "d_class", "--out", str(out)]) == 2
    assert main(["calibrate", str(log), "--vehicle", "no_such_car", "--out", str(out)]) == 2
    assert main(["calibrate", str(log), "--vehicle", "d_class", "--out", str(tmp_path)]) == 2
    assert main(["calibrate", str(log), "--vehicle", "d_class", "--out", str(out), "--workers", "0"]) == 2
    frame = pd.read_parquet(log).drop(columns=["omega_fl"])
    broken = tmp_path / "broken.parquet"
    write_log(broken, frame, read_sidecar(log.with_name("slc70.vehicle.toml"))[0], test={"mu": 0.9})
    capsys.readouterr()
    assert main(["calibrate", str(broken), "--vehicle", "d_class", "--out", str(out)]) == 2
    assert "omega_fl" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("option_args, named", [(["--free", "yaw_inertia"], "yaw_inertia"),
                                                 (["--hold", "mu", "--free", "mu"], "mu")])
def test_hold_and_free_name_known_candidates_only(planted, tmp_path, capsys, option_args, named):
    log, _ = planted
    out = tmp_path / "car.vehicle.toml"
    assert _calibrate(log, out, *option_args) == 2
    assert named in capsys.readouterr().err
    assert not out.exists()
