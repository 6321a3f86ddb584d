"""Planar two-track model (tools.planar): linear limit, friction limit, symmetry, loads."""

import numpy as np
import pytest
from tools.profiles import dlc

from velheal.models import bicycle as bi
from tools import planar
from velheal.models.vehicle import G

KPH = 1 / 3.6
DT = 0.025


def test_straight_line_stays_straight_and_wheels_roll_at_vx(equinox):
    t = np.arange(0, 2, DT)
    df = planar.simulate_planar(equinox, t, np.zeros_like(t), 0.9, 80 * KPH)
    np.testing.assert_array_equal(df.vy, 0.0)
    np.testing.assert_allclose(df.vx, 80 * KPH, rtol=1e-12)
    for w in planar.WHEEL_NAMES:
        np.testing.assert_allclose(df[f"omega_{w}"] * equinox.wheel_radius_m, 80 * KPH, rtol=1e-12)


def test_small_step_steer_yaw_gain_matches_the_linear_bicycle_within_5_percent(equinox):
    u, delta = 80 * KPH, 0.004  # a_y about 0.07 g
    t = np.arange(0, 6, DT)
    df = planar.simulate_planar(equinox, t, np.where(t > 0.5, delta * equinox.steering_ratio, 0.0), 0.9, u)
    end = df.iloc[-1]
    assert end.yaw_rate / delta == pytest.approx(bi.steady_state_yaw_gain(equinox, u), rel=0.05)
    assert end.ay == pytest.approx(u * end.yaw_rate, rel=1e-3)  # steady: a_y = u r
    assert end.vx == pytest.approx(u, rel=1e-12)  # speed held


@pytest.mark.parametrize("mu", [0.5, 0.9])
def test_ramp_steer_peak_lateral_acceleration_lies_within_0p85_and_1p05_mu_g(equinox, mu):
    t = np.arange(0, 8, DT)
    swa = np.radians(30.0) * np.clip(t - 0.5, 0, None)  # 30 deg/s of steering wheel
    df = planar.simulate_planar(equinox, t, swa, mu, 60 * KPH)
    peak = df.ay.max()
    assert 0.85 * mu * G <= peak <= 1.05 * mu * G
    assert df.ay.iloc[-1] < peak  # the ramp reaches past the limit


def test_response_is_odd_in_the_steering(equinox):
    t = np.arange(0, 9, DT)
    pos = planar.simulate_planar(equinox, t, dlc(t, 0.6), 0.9, 80 * KPH)
    neg = planar.simulate_planar(equinox, t, -dlc(t, 0.6), 0.9, 80 * KPH)
    scale = pos.vy.abs().max()
    assert scale > 0.2
    # To the integrator's accuracy: adaptive steps need not mirror exactly (1.6e-4 of the peak seen on scipy 1.17).
    for c in ("vy", "yaw_rate", "ay", "beta"):
        np.testing.assert_allclose(neg[c], -pos[c], atol=1e-3 * pos[c].abs().max())
    np.testing.assert_allclose(neg.vx, pos.vx, rtol=1e-12)
    np.testing.assert_allclose(neg.omega_fl, pos.omega_fr, rtol=1e-6)  # mirrored wheels


def test_quasi_static_loads_keep_the_weight_and_shift_outward_by_the_roll_share(equinox):
    m, h, T = equinox.mass_kg, equinox.cg_height_m, equinox.track_m
    u, r, delta = 20.0, 0.3, 0.05
    fz = planar.wheel_loads(equinox, u, -0.4, r, delta, 0.9)
    assert fz.sum() == pytest.approx(m * G, rel=1e-12)
    assert fz[1] > fz[0] and fz[3] > fz[2]  # left turn: the right wheels carry more
    # the front axle carries roll_stiffness_front_share of the lateral transfer m a_y h / T
    _fz_f, _fz_r = equinox.static_wheel_load_n
    front_transfer, rear_transfer = (fz[1] - fz[0]) / 2, (fz[3] - fz[2]) / 2
    share = front_transfer / (front_transfer + rear_transfer)
    assert share == pytest.approx(equinox.roll_stiffness_front_share, rel=1e-9)
    ay = (front_transfer + rear_transfer) * T / (m * h)
    assert 0.5 * u * r < ay < 1.5 * u * r


def test_coasting_through_a_turn_loses_speed(equinox):
    t = np.arange(0, 4, DT)
    df = planar.simulate_planar(equinox, t, np.full_like(t, 0.8), 0.9, 60 * KPH, hold_speed=False)
    assert df.vx.iloc[-1] < 60 * KPH - 0.05  # the front tires' lateral force has a rearward component
    np.testing.assert_allclose(df.ax, np.gradient(df.vx, t) - df.vy * df.yaw_rate, atol=0.05)
