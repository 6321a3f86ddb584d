"""The ``[simulator]`` keys of a vehicle: one bounded entry each, unknown or out-of-bounds values refused with
the key named (by every command, exit 2), defaults that keep the preset's form."""

import dataclasses
import math

import pytest

from velheal.models.logio import LogError, load_vehicle, preset_names, read_sidecar
from velheal.models.vehicle import SIDECAR_FIELDS, SIMULATOR_KEYS, Vehicle, VehicleError

EIGHT = {"name": "X", "mass_kg": 1500.0, "yaw_inertia_kgm2": 2500.0, "wheel_radius_m": 0.32,
         "cg_to_front_m": 1.2, "cg_to_rear_m": 1.5, "track_m": 1.55, "steering_ratio": 16.0}
NUMERIC = [k for k, key in SIMULATOR_KEYS.items() if not key.choices]


def _sidecar(tmp_path, simulator_lines):
    text = "\n".join(f"{k} = {v!r}" if isinstance(v, str) else f"{k} = {v}" for k, v in EIGHT.items())
    p = tmp_path / "car.vehicle.toml"
    p.write_text(text.replace("'", '"') + "\n\n[simulator]\n" + simulator_lines + "\n")
    return p


def test_every_simulator_parameter_has_one_bounded_key():
    fields = {f.name for f in dataclasses.fields(Vehicle)} - set(SIDECAR_FIELDS) - {"name"}
    assert fields == set(SIMULATOR_KEYS)
    for k, key in SIMULATOR_KEYS.items():
        assert key.meaning, k
        assert key.choices or (key.lo is not None and key.hi is not None and key.lo < key.hi), k


@pytest.mark.parametrize("preset", preset_names())
def test_presets_derive_values_inside_the_bounds(preset):
    v = load_vehicle(preset)
    for k in NUMERIC:
        val = getattr(v, k)
        key = SIMULATOR_KEYS[k]
        assert (val is None and key.optional) or key.lo <= val <= key.hi, k


@pytest.mark.parametrize("key", NUMERIC)
def test_a_value_outside_its_bounds_is_refused_with_the_key_named(key):
    b = SIMULATOR_KEYS[key]
    for bad in (b.hi * 1.5 + 1.0, b.lo - abs(b.lo) * 0.5 - 1.0, float("nan")):
        with pytest.raises(VehicleError) as err:
            Vehicle.from_mapping({**EIGHT, key: bad})
        assert err.value.field == key and key in str(err.value)


@pytest.mark.parametrize("key", [k for k, v in SIMULATOR_KEYS.items() if v.choices])
def test_a_word_outside_its_choices_is_refused(key):
    with pytest.raises(VehicleError) as err:
        Vehicle.from_mapping({**EIGHT, key: "sideways"})
    assert err.value.field == key


def test_a_value_inside_its_bounds_is_taken():
    for key in NUMERIC:
        b = SIMULATOR_KEYS[key]
        value = min(b.hi, max(b.lo, getattr(Vehicle.from_mapping(EIGHT), key) or b.lo))
        if key.startswith("roll_centre"):
            value = 0.1
        v = Vehicle.from_mapping({**EIGHT, key: value})
        assert getattr(v, key) == value and key not in v.assumptions()


def test_unknown_and_misplaced_simulator_keys_are_refused_in_a_sidecar(tmp_path):
    with pytest.raises(LogError) as err:
        read_sidecar(_sidecar(tmp_path, "roll_center_height_front_m = 0.1"))  # American spelling: unknown
    assert err.value.column == "roll_center_height_front_m"
    with pytest.raises(LogError) as err:
        read_sidecar(_sidecar(tmp_path, "mass_kg = 1400.0"))
    assert err.value.column == "mass_kg"
    with pytest.raises(LogError) as err:
        read_sidecar(_sidecar(tmp_path, "fiala_shape = 40.0"))
    assert err.value.column == "fiala_shape"
    v = read_sidecar(_sidecar(tmp_path, "fiala_shape = 2\nreference_point = \"sprung_cg\""))[0]
    assert v.fiala_shape == 2.0 and v.reference_point == "sprung_cg"


def test_every_command_refuses_a_bad_simulator_key_with_exit_2(tmp_path, capsys):
    from velheal.pipelines.cli import main

    car = _sidecar(tmp_path, "steer_lag_s = 5.0")
    assert main(["sweep", "--out", str(tmp_path / "s"), "--vehicle", str(car), "--quiet"]) == 2
    assert "steer_lag_s" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_a_roll_centre_at_or_above_the_cg_is_refused():
    h = Vehicle.from_mapping(EIGHT).cg_height_m
    with pytest.raises(VehicleError) as err:
        Vehicle.from_mapping({**EIGHT, "roll_centre_height_rear_m": h})
    assert err.value.field == "roll_centre_height_rear_m"


def test_default_roll_centres_are_on_the_ground_with_vertical_slides():
    v = Vehicle.from_mapping(EIGHT)
    assert v.roll_axis_height_m == 0.0 and v.suspension_axis_angle_rad == (0.0, 0.0)


def test_roll_gradient_is_kept_when_the_roll_axis_rises():
    """Total roll stiffness m_s g (h - h_ra) / gradient: the same roll per g about a higher axis."""
    stiff = {**EIGHT, "roll_gradient_deg_per_g": 3.0}  # both axles need bars beyond their springs
    low = Vehicle.from_mapping(stiff)
    high = Vehicle.from_mapping({**stiff, "roll_centre_height_front_m": 0.1, "roll_centre_height_rear_m": 0.2})
    assert high.roll_axis_height_m == pytest.approx((1.5 * 0.1 + 1.2 * 0.2) / 2.7)

    def total(v):
        k_f, k_r = v.suspension_stiffness_n_per_m
        bar_f, bar_r = v.anti_roll_stiffness_n_per_m
        t2 = v.track_m ** 2
        return (k_f + k_r) * t2 / 2 + (bar_f + bar_r) * t2

    for v in (low, high):
        assert min(v.anti_roll_stiffness_n_per_m) > 0
        arm = v.cg_height_m - v.roll_axis_height_m
        assert total(v) == pytest.approx(v.sprung_mass_kg * 9.81 * arm / math.radians(v.roll_gradient_deg_per_g))
    theta_f, theta_r = high.suspension_axis_angle_rad
    assert math.tan(theta_f) == pytest.approx(0.1 / (0.5 * high.track_m))
    assert math.tan(theta_r) == pytest.approx(0.2 / (0.5 * high.track_m))


def test_cornering_stiffness_follows_its_load_peak_key():
    base = Vehicle.from_mapping(EIGHT)
    early = Vehicle.from_mapping({**EIGHT, "c_alpha_peak_load_ratio": 1.0})
    # C_alpha(Fz) = PKY1 Fz0 sin(2 atan(Fz / (PKY2 Fz0))): a lower peak load gives more stiffness below it
    fz_f, _ = base.static_wheel_load_n
    fz0 = base.tire_nominal_load_n
    ratio = math.sin(2 * math.atan(fz_f / fz0)) / math.sin(2 * math.atan(fz_f / (2.0127 * fz0)))
    assert early.c_alpha_front_n_per_rad / base.c_alpha_front_n_per_rad == pytest.approx(ratio)


def test_new_keys_round_trip_through_a_written_sidecar(tmp_path):
    import numpy as np
    import pandas as pd

    from velheal.models.logio import read_log, write_log

    v = Vehicle.from_mapping({**EIGHT, "roll_centre_height_front_m": 0.08, "roll_centre_height_rear_m": 0.12,
                              "reference_point": "sprung_cg", "steer_lag_s": 0.0, "fiala_shape": 1.8,
                              "friction_load_sensitivity": 0.15, "c_alpha_peak_load_ratio": 1.6})
    t = np.arange(40) * 0.025
    frame = pd.DataFrame({"t": t, "swa": 0 * t, "vx": 10 + 0 * t})
    back = read_log(write_log(tmp_path / "x.parquet", frame, v), require=["vx"]).vehicle
    assert back == v


def test_regen_refuses_a_log_whose_sidecar_has_an_unknown_simulator_key(tmp_path, capsys):
    import numpy as np
    import pandas as pd

    from velheal.models.logio import sidecar_path, write_log
    from velheal.pipelines.cli import main

    t = np.arange(80) * 0.025
    frame = pd.DataFrame({"t": t, "swa": 0 * t, "omega_fl": 30 + 0 * t, "omega_fr": 30 + 0 * t,
                          "omega_rl": 30 + 0 * t, "omega_rr": 30 + 0 * t, "ax": 0 * t, "ay": 0 * t,
                          "yaw_rate": 0 * t, "vx": 10 + 0 * t, "vy": 0 * t})
    log = write_log(tmp_path / "run.parquet", frame, Vehicle.from_mapping(EIGHT))
    side = sidecar_path(log)
    side.write_text(side.read_text() + "\n[simulator]\nsteering_lag_s = 0.01\n")
    assert main(["regen", str(log), "--mu", "0.5", "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "steering_lag_s" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
