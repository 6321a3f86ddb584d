"""Sensor noise model: determinism, which channels change, noise levels, encoder and quantisation."""

import math

import numpy as np
import pandas as pd
import pytest

from velheal.models.sensors import MEASURED_COLUMNS, SensorNoise, apply_sensor_noise, encoder_wheel_speed

DT = 0.025


def frame(n=800, omega=50.0, swa=0.3):
    t = np.arange(n) * DT
    return pd.DataFrame({
        "t": t, "swa": np.full(n, swa), **{c: np.full(n, omega) for c in
                                          ("omega_fl", "omega_fr", "omega_rl", "omega_rr")},
        "ax": np.zeros(n), "ay": np.zeros(n), "yaw_rate": np.zeros(n),
        "vx": np.full(n, omega * 0.3), "vy": np.linspace(-1, 1, n), "beta": np.zeros(n),
    })


def test_seeded_and_deterministic():
    f = frame()
    a = apply_sensor_noise(f, SensorNoise(), seed=7, wheel_radius_m=0.3)
    b = apply_sensor_noise(f, SensorNoise(), seed=7, wheel_radius_m=0.3)
    c = apply_sensor_noise(f, SensorNoise(), seed=8, wheel_radius_m=0.3)
    pd.testing.assert_frame_equal(a, b)
    assert not np.allclose(a["ay"], c["ay"])


def test_only_measured_channels_change_and_input_untouched():
    f = frame()
    before = f.copy()
    out = apply_sensor_noise(f, SensorNoise(), seed=1)
    pd.testing.assert_frame_equal(f, before)
    for c in ("t", "vx", "vy", "beta"):
        np.testing.assert_array_equal(out[c], f[c])
    for c in MEASURED_COLUMNS:
        assert not np.array_equal(out[c], f[c]), c
    assert list(out.columns) == list(f.columns)


def test_accelerometer_and_gyro_noise_levels():
    n = SensorNoise()
    f = frame(n=20000)
    out = apply_sensor_noise(f, n, seed=3)
    band = 0.5 / DT
    white = n.accel_noise_density_ug_per_rthz * 1e-6 * 9.81 * math.sqrt(band)
    acc = math.hypot(white, n.accel_vibration_std_mps2)
    gyro = math.radians(n.gyro_noise_density_dps_per_rthz) * math.sqrt(band)
    assert np.std(out["ax"]) == pytest.approx(acc, rel=0.05)
    assert np.std(out["ay"]) == pytest.approx(acc, rel=0.05)
    assert np.std(out["yaw_rate"]) == pytest.approx(gyro, rel=0.05)
    # biases: one draw per run, spread over seeds as stated
    short = frame(n=400)
    means = np.array([apply_sensor_noise(short, n, seed=s)["ax"].mean() for s in range(150)])
    assert np.std(means) == pytest.approx(n.accel_bias_std_mps2, rel=0.25)
    gmeans = np.array([apply_sensor_noise(short, n, seed=s)["yaw_rate"].mean() for s in range(150)])
    assert np.std(gmeans) == pytest.approx(math.radians(n.gyro_bias_std_dps), rel=0.25)


def test_swa_quantised_to_resolution():
    f = frame()
    f["swa"] = np.radians(np.linspace(-90, 90, len(f)))
    out = apply_sensor_noise(f, SensorNoise(), seed=2)
    q = np.degrees(out["swa"].to_numpy()) / 0.1
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    assert np.abs(np.degrees(out["swa"] - f["swa"])).max() < 0.3 * 5 + 0.05 + 1e-9


def test_encoder_exact_without_errors_and_noisy_with_defaults():
    t = np.arange(400) * DT
    w = np.full_like(t, 60.0)
    clean = encoder_wheel_speed(t, w, SensorNoise.none(), np.random.default_rng(0))
    np.testing.assert_allclose(clean, 60.0, atol=1e-8)
    noisy = encoder_wheel_speed(t, w, SensorNoise(), np.random.default_rng(0))
    err = noisy - 60.0
    assert abs(err.mean()) < 0.01
    assert 0.005 < err.std() < 0.2  # tooth pitch error and jitter show, as a small fraction of the speed


def test_encoder_is_a_period_measurement_over_the_last_interval():
    t = np.arange(400) * DT
    w = np.where(t < 5, 60.0, np.maximum(60.0 - 12.0 * (t - 5), 5.0))  # constant deceleration 12 rad/s^2
    m = encoder_wheel_speed(t, w, SensorNoise.none(), np.random.default_rng(0))
    sel = (t > 5.2) & (t < 9.0)
    # the average over the last 25 ms lags the true rate by ~12.5 ms: 0.15 rad/s here (tooth timing adds less)
    lag = m[sel] - w[sel]
    assert np.all(lag > 0.05) and np.all(lag < 0.3)


def test_encoder_low_speed_and_standstill():
    t = np.arange(400) * DT
    slow = encoder_wheel_speed(t, np.full_like(t, 2.0), SensorNoise(), np.random.default_rng(1))
    np.testing.assert_allclose(slow, 2.0, rtol=0.02)  # fewer than 2 edges per sample: last tooth period
    still = encoder_wheel_speed(t, np.zeros_like(t), SensorNoise(), np.random.default_rng(1))
    np.testing.assert_array_equal(still, 0.0)
    stop = encoder_wheel_speed(t, np.where(t < 2, 20.0, 0.0), SensorNoise(), np.random.default_rng(1))
    assert stop[t > 2.0 + SensorNoise().wheel_stop_timeout_s + 0.05].max() == 0.0
    assert stop[(t > 0.1) & (t < 1.9)].min() > 19.0


def test_can_resolution_needs_the_radius():
    f = frame()
    r = 0.32
    out = apply_sensor_noise(f, SensorNoise(), seed=4, wheel_radius_m=r)
    lsb = SensorNoise().wheel_speed_lsb_kph
    q = out["omega_fl"].to_numpy() * r * 3.6 / lsb
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    raw = apply_sensor_noise(f, SensorNoise(), seed=4)["omega_fl"].to_numpy() * r * 3.6 / lsb
    assert np.abs(raw - np.round(raw)).max() > 0.1


def test_bad_input_refused_with_precise_errors():
    f = frame()
    with pytest.raises(ValueError, match="yaw_rate"):
        apply_sensor_noise(f.drop(columns=["yaw_rate"]), SensorNoise(), seed=1)
    with pytest.raises(ValueError, match="seed"):
        apply_sensor_noise(f, SensorNoise(), seed=-1)
    with pytest.raises(ValueError, match="wheel_radius_m"):
        apply_sensor_noise(f, SensorNoise(), seed=1, wheel_radius_m=3.0)
    g = f.copy()
    g.loc[5, "t"] = g.loc[4, "t"]
    with pytest.raises(ValueError, match="row 6"):
        apply_sensor_noise(g, SensorNoise(), seed=1)
    g = f.copy()
    g.loc[3, "ax"] = np.nan
    with pytest.raises(ValueError, match="'ax'"):
        apply_sensor_noise(g, SensorNoise(), seed=1)
    with pytest.raises(ValueError, match="accel_bias_std_mps2"):
        SensorNoise(accel_bias_std_mps2=-0.1)
    with pytest.raises(ValueError, match="wheel_teeth_per_rev"):
        SensorNoise(wheel_teeth_per_rev=0)
    with pytest.raises(TypeError):
        apply_sensor_noise(f, {"accel_bias_std_mps2": 0.1}, seed=1)
