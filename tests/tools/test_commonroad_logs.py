"""The shipped CommonRoad logs (data/logs) and their generator."""

import dataclasses
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from velheal.models.logio import LOG_COLUMNS, read_log
from tools import commonroad_logs as cl

LOGS = Path(__file__).resolve().parents[2] / "data" / "logs"
NAMES = [m.name for m in cl.maneuvers()]
G = 9.81


def load(name):
    return read_log(LOGS / f"{name}.parquet", require=LOG_COLUMNS)


@pytest.mark.parametrize("name", NAMES)
def test_shipped_log_has_clean_and_noisy_variant_in_contract_format(name):
    clean, noisy = load(name), read_log(LOGS / f"{name}_noisy.parquet", require=LOG_COLUMNS)
    for log in (clean, noisy):
        f = log.frame
        assert set(LOG_COLUMNS) | {"beta", "mu"} <= set(f.columns)
        np.testing.assert_allclose(np.diff(f["t"]), 0.025, atol=1e-9)
        assert 10.0 <= len(f) * 0.025 <= 30.0
        for key in ("maneuver", "mu", "vehicle_model", "note"):
            assert key in log.test, key
        assert "CommonRoad" in log.test["vehicle_model"]
        np.testing.assert_array_equal(f["mu"], log.mu)
        assert "steering ratio 16" in log.test["note"].lower()
    # the noisy variant differs only in the measured channels; ground truth is shared
    for c in ("t", "vx", "vy", "beta", "mu"):
        np.testing.assert_array_equal(clean.frame[c], noisy.frame[c])
    for c in ("swa", "omega_fl", "omega_rr", "ax", "ay", "yaw_rate"):
        assert not np.array_equal(clean.frame[c], noisy.frame[c]), c
    assert noisy.metadata["sensor_noise"]["seed"] == cl.noise_seed(name)
    assert clean.vehicle == noisy.vehicle


def test_shipped_set_is_complete_and_small():
    files = {p.name for p in LOGS.glob("*.parquet")}
    assert files == {f"{n}.parquet" for n in NAMES} | {f"{n}_noisy.parquet" for n in NAMES}
    total = sum(p.stat().st_size for p in LOGS.iterdir() if p.is_file())
    assert total < 5e6
    assert (LOGS / "README.md").is_file()
    readme = (LOGS / "README.md").read_text(encoding="utf-8")
    for n in NAMES:
        assert n in readme, n


@pytest.mark.parametrize("name", NAMES)
def test_accelerometer_is_consistent_with_the_velocities(name):
    """ax = u' - v r and ay = v' + u r (central differences of the 40 Hz ground truth)."""
    f = load(name).frame
    u, v, r = f["vx"].to_numpy(), f["vy"].to_numpy(), f["yaw_rate"].to_numpy()
    ex = f["ax"].to_numpy() - (np.gradient(u, 0.025) - v * r)
    ey = f["ay"].to_numpy() - (np.gradient(v, 0.025) + u * r)
    assert np.sqrt(np.mean(ex ** 2)) < 0.02 and np.abs(ex).max() < 0.2
    assert np.sqrt(np.mean(ey ** 2)) < 0.02 and np.abs(ey).max() < 0.2


def test_shipped_logs_mirror_the_thesis_tests():
    lon1 = load("lon1_wide_speed_range").frame
    assert lon1["vx"].min() * 3.6 < 15 and lon1["vx"].max() * 3.6 > 110
    for name, kph in (("lon2_dlc_mu06", 60), ("lat1_dlc_85kph_dry", 85), ("lat2_step_steer_70kph", 70)):
        f = load(name).frame
        assert np.abs(f["vx"] * 3.6 - kph).max() < 1.5, name
    assert load("lon2_dlc_mu06").mu == 0.6 and load("lon3_accel_brake_steer_mu06").mu == 0.6
    lat3 = load("lat3_low_speed_step_steer_wet").frame
    turn = lat3[(lat3["t"] > 4) & (lat3["t"] < 10)]
    assert (turn["yaw_rate"] > 0.5).all()  # a left turn: the right (outer) wheels run faster
    assert (turn["omega_fr"] > turn["omega_fl"]).all() and (turn["omega_rr"] > turn["omega_rl"]).all()
    ice = load("lat4_harsh_steer_ice_lt20kph")
    f = ice.frame
    assert ice.mu == 0.2 and f["vx"].max() * 3.6 < 20
    # saturation: |ay| reaches the friction limit and stays there while |swa| keeps its large values
    ay_lim = ice.mu * G
    assert 0.9 * ay_lim < f["ay"].abs().max() < 1.15 * ay_lim
    at_limit = f["ay"].abs() > 0.95 * ay_lim
    assert at_limit.sum() >= 40  # at least a second at the limit
    flick = load("lat6_flick_80kph")
    f = flick.frame
    assert np.abs(f["vx"].iloc[: int(9 / 0.025)] * 3.6 - 80).max() < 1.0
    assert f["vy"].abs().max() > 3.0  # several m/s of lateral velocity
    # onset of loss of control: sideslip still growing at the end while the steering is back near zero
    tail = f.iloc[-20:]
    assert np.all(np.diff(tail["vy"].abs()) > 0) and abs(tail["swa"].iloc[-1]) < math.radians(10)
    assert "t = " in flick.test["stop_reason"]
    # the vehicle is not used in healing (the CommonRoad vehicles are foreign to our presets)
    assert "BMW" in flick.vehicle.name


def test_sidecar_vehicle_from_commonroad_parameters():
    pytest.importorskip("vehiclemodels")
    for vid, name in cl.COMMONROAD_VEHICLES.items():
        p = cl.commonroad_parameters(vid, 1.0)
        v = cl.sidecar_vehicle(vid, p)
        assert name in v.name
        assert v.mass_kg == pytest.approx(p.m, rel=1e-6)
        assert v.yaw_inertia_kgm2 == pytest.approx(p.I_z, rel=1e-6)
        assert v.track_m == pytest.approx(0.5 * (p.T_f + p.T_r), abs=1e-5)
        assert v.drivetrain == ("fwd" if vid == 1 else "rwd")
        import vehiclemodels
        params_dir = Path(vehiclemodels.__file__).parent / "parameters"
        header = (params_dir / f"parameters_vehicle{vid}.yaml").read_text()
        assert f"taken from a {name}" in header
    p = cl.commonroad_parameters(1, 0.5)
    base = cl.commonroad_parameters(1, 1.0)
    assert p.tire.p_dy1 == pytest.approx(0.5 * base.tire.p_dy1)
    assert p.tire.p_dx1 == pytest.approx(0.5 * base.tire.p_dx1)
    assert p.tire.p_hy1 == 0.0 and p.tire.p_vy1 == 0.0
    assert p.steering.v_max == cl.STEER_RATE_LIMIT_RAD_S


def steady_turn(**kw):
    m = cl.Maneuver("steady_turn", 1, 1.0, 8.0, "steady turn", "-", "test",
                    swa_deg=lambda t: 60.0 * cl.smooth_step(t, 0.5, 0.5), speed_kph=cl._const(40.0))
    return dataclasses.replace(m, **kw)


def test_generated_run_physics():
    pytest.importorskip("vehiclemodels")
    f, diag = cl.simulate_with_diagnostics(steady_turn())
    assert len(f) == 320 and diag["stop_reason"] == "end of maneuver"
    steady = f[f["t"] > 5.0]
    u_r = steady["vx"] * steady["yaw_rate"]
    # steady cornering: v' = 0, so ay = u r (within 1 %); swa follows the target
    np.testing.assert_allclose(steady["ay"], u_r, rtol=0.01)
    assert steady["ay"].mean() > 3.0  # a real turn (left, positive)
    np.testing.assert_allclose(np.degrees(steady["swa"]), 60.0, atol=0.1)
    np.testing.assert_allclose(steady["vx"] * 3.6, 40.0, atol=0.5)  # speed controller holds the target
    # accelerometer consistency over the whole run, ax = u' - v r
    u, v, r = f["vx"].to_numpy(), f["vy"].to_numpy(), f["yaw_rate"].to_numpy()
    ex = f["ax"].to_numpy() - (np.gradient(u, 0.025) - v * r)
    assert np.abs(ex[2:-2]).max() < 0.05
    # wheel speeds ~ ground speeds: outer (right) wheels faster in a left turn
    assert (steady["omega_fr"] > steady["omega_fl"]).all() and (steady["omega_rr"] > steady["omega_rl"]).all()
    # deterministic
    f2 = cl.simulate(steady_turn())
    pd.testing.assert_frame_equal(f, f2)


def test_generator_refuses_profiles_and_runs_outside_the_model():
    pytest.importorskip("vehiclemodels")
    fast = steady_turn(swa_deg=lambda t: 200.0 * cl.smooth_step(t, 0.5, 0.1))
    with pytest.raises(ValueError, match="rad/s"):
        cl.simulate(fast)
    # a dry-road flick on the van lifts a wheel, which the model does not represent
    lift = steady_turn(vehicle_id=3, duration_s=3.0, speed_kph=cl._const(80.0),
                       swa_deg=lambda t: 100.0 * cl.bump(t, 0.5, 0.9))
    with pytest.raises(cl.SimulationError, match="wheel lift"):
        cl.simulate(lift)
    # with a stop criterion the same run ends there instead
    f, diag = cl.simulate_with_diagnostics(dataclasses.replace(lift, stop_abs_beta_deg=20.0))
    assert "wheel lift" in diag["stop_reason"] and len(f) < 120
    with pytest.raises(ValueError, match="vehicle_id"):
        cl.commonroad_parameters(4, 1.0)
    with pytest.raises(ValueError, match="unknown log"):
        cl.generate("/nonexistent-out", ["no_such_log"])


def test_regenerating_a_shipped_log_gives_the_shipped_files(tmp_path):
    pytest.importorskip("vehiclemodels")
    name = "lat6_flick_80kph"
    cl.generate(tmp_path, [name])
    for stem in (name, f"{name}_noisy"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / f"{stem}.parquet"),
                                      pd.read_parquet(LOGS / f"{stem}.parquet"), check_exact=True)
        new = tomllib.loads((tmp_path / f"{stem}.vehicle.toml").read_text())
        old = tomllib.loads((LOGS / f"{stem}.vehicle.toml").read_text())
        assert new == old


def test_missing_extra_gives_a_clear_error(monkeypatch, capsys):
    for mod in [m for m in sys.modules if m == "vehiclemodels" or m.startswith("vehiclemodels.")]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setitem(sys.modules, "vehiclemodels", None)
    monkeypatch.setitem(sys.modules, "vehiclemodels.init_mb", None)
    with pytest.raises(cl.MissingExtraError, match=r"pip install '\.\[logs\]'"):
        cl.commonroad_parameters(1, 1.0)
    assert cl.main(["--out", "/nonexistent-out"]) == 2
    assert "commonroad-vehicle-models" in capsys.readouterr().err
    assert cl.main(["--out", "x", "--list"]) == 0
