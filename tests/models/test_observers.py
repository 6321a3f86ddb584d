"""Observer baselines (models.observers) on planar-model logs whose truth is known."""

import numpy as np
import pandas as pd
import pytest
from tools.profiles import dlc
from scipy.linalg import expm

from velheal.models import observers as ob
from tools import planar
from velheal.models.logio import load_vehicle

KPH = 1 / 3.6
T = np.arange(0, 10, 0.025)  # 40 Hz


@pytest.fixture(scope="module")
def gentle(equinox):  # a_y peak 1.7 m/s^2: the tires nearly linear
    return planar.simulate_planar(equinox, T, dlc(T, 0.2), 0.9, 80 * KPH)


@pytest.fixture(scope="module")
def moderate(equinox):  # a_y peak 4.0 m/s^2 (0.45 mu g): Fiala noticeably nonlinear
    return planar.simulate_planar(equinox, T, dlc(T, 0.5), 0.9, 80 * KPH)


def rmse(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def test_wheel_speed_vx_is_exact_under_free_rolling_on_a_non_steered_free_axle():
    v = load_vehicle("c_class_hatchback")  # fwd: the free rear axle is used
    df = planar.simulate_planar(v, T, dlc(T, 0.8), 0.7, 70 * KPH)
    np.testing.assert_allclose(ob.wheel_speed_vx(df, v), df.vx, rtol=1e-12)


@pytest.mark.parametrize("name", ["e_class", "chevrolet_equinox"])  # rwd (front axle), awd (all four)
def test_wheel_speed_vx_error_under_free_rolling_is_bounded_by_vy_tan_delta(name):
    v = load_vehicle(name)
    df = planar.simulate_planar(v, T, dlc(T, 0.8), 0.7, 70 * KPH)
    err = np.abs(ob.wheel_speed_vx(df, v) - df.vx)
    assert err.max() > 0
    np.testing.assert_array_less(err, np.abs(df.vy * np.tan(df.delta)) + 1e-9)


def _straight(omega_rl_rr_fl_fr_factor, ax, vehicle, vx=20.0):
    f = np.asarray(omega_rl_rr_fl_fr_factor)
    w = vx / vehicle.wheel_radius_m
    return pd.DataFrame({"t": [0.0], "swa": [0.0], "omega_fl": [w * f[0]], "omega_fr": [w * f[1]],
                         "omega_rl": [w * f[2]], "omega_rr": [w * f[3]], "ax": [ax], "ay": [0.0],
                         "yaw_rate": [0.0]})


# columns: drivetrain, a_x (m/s^2), wheel-speed factors FL FR RL RR, the factor the estimate must equal
SLIP_CASES = [
    ("rwd", 2.0, (1.0, 1.0, 1.05, 1.06), 1.0),  # driving: non-driven front
    ("fwd", 2.0, (1.05, 1.06, 1.0, 1.0), 1.0),  # driving: non-driven rear
    ("awd", 2.0, (1.03, 1.04, 1.02, 1.05), 1.02),  # driving awd: the slowest
    ("rwd", -5.0, (0.97, 0.96, 0.99, 0.98), 0.99),  # braking: the fastest
    ("awd", 0.0, (1.0, 1.0, 1.01, 1.01), 1.005),  # cruising awd: the mean
]


@pytest.mark.parametrize("drivetrain, ax, factors, expected", SLIP_CASES)
def test_wheel_speed_vx_picks_the_least_slipping_wheels(drivetrain, ax, factors, expected):
    v = load_vehicle("d_class").replace(drivetrain=drivetrain)
    assert ob.wheel_speed_vx(_straight(factors, ax, v), v)[0] == pytest.approx(20.0 * expected, rel=1e-12)


@pytest.mark.parametrize("log, tolerance", [("gentle", 0.02), ("moderate", 0.08)])  # measured 0.007, 0.052 m/s
def test_kalman_vy_tracks_the_planar_truth(request, equinox, log, tolerance):
    df = request.getfixturevalue(log)
    assert rmse(ob.kalman_vy(df, equinox), df.vy) < tolerance


def test_kalman_vy_with_sensor_noise_stays_accurate(equinox, gentle):
    rng = np.random.default_rng(7)
    noisy = gentle.copy()
    noisy["yaw_rate"] += rng.normal(0.0, 0.005, len(noisy))  # rad/s, gyro
    noisy["ay"] += rng.normal(0.0, 0.1, len(noisy))  # m/s^2, accelerometer
    assert rmse(ob.kalman_vy(noisy, equinox), gentle.vy) < 0.03  # measured 0.014 m/s


def test_streaming_steps_equal_the_batch(equinox, moderate):
    batch = ob.kalman_vy(moderate, equinox)
    kf = ob.BicycleKalmanFilter(equinox)
    stream = np.array([kf.step(row) for _, row in moderate.iterrows()])
    np.testing.assert_array_equal(stream, batch)
    vx = ob.WheelSpeedVx(equinox)
    np.testing.assert_array_equal([vx.step(row) for _, row in moderate.iterrows()],
                                  ob.wheel_speed_vx(moderate, equinox))


def test_below_the_speed_guard_vy_is_kinematic(equinox):
    t = np.arange(0, 3, 0.025)
    df = planar.simulate_planar(equinox, t, np.full_like(t, 3.0), 0.9, 1.5)  # 1.5 m/s, tight turn
    vy = ob.kalman_vy(df, equinox)
    assert np.all(np.isfinite(vy))
    np.testing.assert_allclose(vy, equinox.cg_to_rear_m * df.yaw_rate, rtol=1e-12)


def test_series_matrix_exponential_equals_scipy():
    rng = np.random.default_rng(3)
    for scale in (1e-3, 0.3, 3.0, 30.0):
        M = rng.normal(0, scale, (3, 3))
        np.testing.assert_allclose(ob._expm(M), expm(M), rtol=1e-11, atol=1e-13 * np.abs(expm(M)).max())
