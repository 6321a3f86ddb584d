import math

import numpy as np
import pandas as pd
import pytest

from velheal.estimator.features import (
    DT_S,
    FEATURE_SETS,
    G_MPS2,
    FeatureSet,
    FeatureStream,
    VehicleConstants,
    compute_features,
    get_feature_set,
)
from tools.synthetic import THESIS_VEHICLES, simulate, steering

V = VehicleConstants(1500.0, 2500.0, 0.3, 1.2, 1.6, 1.5, 16.0, "test car")


def tiny_log(n=6):
    t = np.arange(n) * DT_S
    return pd.DataFrame({
        "t": t, "swa": 0.16 * np.arange(n), "omega_fl": np.full(n, 100.0), "omega_fr": np.full(n, 110.0),
        "omega_rl": np.full(n, 100.0), "omega_rr": np.full(n, 300.0), "ax": np.full(n, 1.0),
        "ay": np.linspace(0.0, 5.0, n), "yaw_rate": 0.1 * np.arange(n), "vx": np.full(n, 30.0),
        "vy": np.linspace(0.0, 0.5, n),
    })


# field, bad value
@pytest.mark.parametrize("field,value", [("mass_kg", -1.0), ("track_m", 0.0), ("wheel_radius_m", math.nan),
                                         ("steering_ratio", 1.0)])
def test_vehicle_constants_refuse_impossible_values(field, value):
    kwargs = dict(mass_kg=1500, yaw_inertia_kgm2=2500, wheel_radius_m=0.3, cg_to_front_m=1.2, cg_to_rear_m=1.6,
                  track_m=1.5, steering_ratio=16.0)
    kwargs[field] = value
    with pytest.raises(ValueError, match=field):
        VehicleConstants(**kwargs)


def test_thesis_sets_are_the_chapter_4_features():
    assert get_feature_set("thesis_vx").features == ("ws_fl", "ws_fr", "ws_rl", "ws_rr", "yaw_rate", "delta", "ax")
    assert get_feature_set("thesis_vy").features == (
        "ws_fl", "ws_fr", "ws_rl", "ws_rr", "delta", "m_ay", "m_vdot", "iz_rdot",
        "ay_fl", "ay_fr", "ay_rl", "ay_rr", "prev")
    assert get_feature_set("thesis_vx").wheel_clip == ("absolute", pytest.approx(150.0 / 3.6))


def test_thesis_lateral_features_match_hand_computation():
    df = tiny_log()
    f = compute_features(df, V, "thesis_vy")
    k = 4
    r, ay = 0.1 * k, 5.0 * k / 5
    rdot = (r - 0.1 * (k - 3)) / (3 * DT_S)  # last three 25 ms steps
    assert f["delta"][k] == pytest.approx(0.16 * k / 16.0)
    assert f["m_ay"][k] == pytest.approx(1500.0 * ay)
    assert f["m_vdot"][k] == pytest.approx(1500.0 * (ay - r * 30.0))
    assert f["iz_rdot"][k] == pytest.approx(2500.0 * rdot)
    assert f["ay_fl"][k] == pytest.approx(ay + 0.5 * 1.5 * r * r + 1.2 * rdot)  # eq. 4.5
    assert f["ay_rr"][k] == pytest.approx(ay - 0.5 * 1.5 * r * r - 1.6 * rdot)
    assert f["prev"][k] == pytest.approx(df["vy"][k - 1])
    assert f["prev"][0] == df["vy"][0]  # history before the log = first sample
    assert f["ws_rr_max150kph"][k] == pytest.approx(150 / 3.6)  # 90 m/s clipped at 150 kph


def test_relative_wheel_clip_catches_a_spinning_wheel_at_any_speed():
    f = compute_features(tiny_log(), V, "wheels_vx")
    assert f["ws_fr_rel1.5+2"][0] == pytest.approx(33.0)
    assert f["ws_rr_rel1.5+2"][0] == pytest.approx(1.5 * 30.0 + 2.0)


def test_kinematic_history_features_look_back_the_documented_steps():
    df = tiny_log(20)
    f = compute_features(df, V, "kinematic_vy")
    assert np.array_equal(f["ay_g_lag4"].to_numpy()[4:], (df["ay"] / G_MPS2).to_numpy()[:-4])
    assert np.all(f["ay_g_lag12"].to_numpy()[:12] == df["ay"][0] / G_MPS2)


@pytest.mark.parametrize("name", sorted(FEATURE_SETS) + ["gm"])
def test_streaming_features_equal_batch_features_bit_for_bit(name):
    fs = (FeatureSet("gm", "vy", ("iz_rdot", "ru_g_lag3", "prev"), rdot=("gasser_muller", 0.04, 7))
          if name == "gm" else get_feature_set(name))
    v = THESIS_VEHICLES["E-class"]
    df = simulate(v, steering("sine", 3.0, 1.5), 20.0, noise=1.0, seed=3, substeps=1)
    rng = np.random.default_rng(0)
    u = df["vx"].to_numpy() + rng.normal(0, 0.1, len(df))
    prev = rng.normal(0, 0.2, len(df))
    batch = compute_features(df, v, fs, u=u, prev_target=prev).to_numpy()
    stream = FeatureStream(v, fs)
    rows = [stream.push(*[float(df[c][k]) for c in ("swa", "omega_fl", "omega_fr", "omega_rl", "omega_rr", "ax", "ay",
                                                     "yaw_rate")], float(u[k]), float(prev[k])) for k in range(len(df))]
    assert np.array_equal(np.array(rows), batch)


def test_unknown_quantity_is_refused():
    with pytest.raises(ValueError, match="unknown quantity"):
        FeatureSet("bad", "vy", ("ay_g", "sideslip"))
