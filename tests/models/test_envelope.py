"""Bobier–Gerdes envelope (models.envelope): eq. 6.1-6.3 by hand, membership and exceedance, plot lines."""

import numpy as np
import pytest

from velheal.models import envelope as en
from velheal.models.logio import load_vehicle, preset_names
from velheal.models.vehicle import G

KPH = 1 / 3.6


@pytest.mark.parametrize("name", preset_names())
def test_bounds_follow_eq_6_1_and_the_rear_axle_in_eq_6_2(name):
    v = load_vehicle(name)
    env = en.envelope(v, 80 * KPH, 0.6)
    assert env.r_max == pytest.approx(0.6 * G / (80 * KPH), rel=1e-15)
    fz_r = v.mass_kg * G * v.cg_to_front_m / v.wheelbase_m  # rear axle load
    c_r = 2 * v.c_alpha_rear_n_per_rad  # rear axle stiffness
    assert env.alpha_sl_r == pytest.approx(np.arctan(3 * 0.6 * fz_r / c_r), rel=1e-14)


def test_rear_slip_angle_differs_from_the_front_one_on_a_front_heavy_car():
    env = en.envelope(load_vehicle("c_class_hatchback"), 20.0, 0.9)
    assert abs(env.alpha_sl_r - env.alpha_sl_f) > 0.05 * env.alpha_sl_f  # the symbol of eq. 6.2 matters


def test_exceedance_is_zero_inside_and_the_relative_overshoot_outside():
    env = en.envelope(load_vehicle("chevrolet_equinox"), 60 * KPH, 0.8)
    t = env.tan_alpha_sl_r
    r = np.array([0.0, 0.5 * env.r_max, 1.2 * env.r_max, 0.0, 0.3 * env.r_max])
    beta = env.b * r / env.vx + np.array([0.0, 0.5 * t, 0.0, -1.5 * t, 1.1 * t])
    np.testing.assert_allclose(en.exceedance(env, beta, r), [0.0, 0.0, 0.2, 0.5, 0.1], atol=1e-12)
    np.testing.assert_array_equal(en.inside(env, beta, r), [True, True, False, False, False])


def test_membership_is_symmetric_and_vectorised():
    env = en.envelope(load_vehicle("d_class"), 25.0, 0.5)
    rng = np.random.default_rng(1)
    beta = rng.uniform(-0.2, 0.2, (30, 40))
    r = rng.uniform(-0.4, 0.4, (30, 40))
    e = en.exceedance(env, beta, r)
    assert e.shape == (30, 40)
    np.testing.assert_array_equal(e, en.exceedance(env, -beta, -r))
    assert 0 < en.inside(env, beta, r).mean() < 1  # the sample straddles the boundary


def test_polygon_vertices_lie_on_the_boundary():
    env = en.envelope(load_vehicle("e_class"), 100 * KPH, 0.4)
    beta, r = en.boundary(env)
    assert beta[0] == beta[-1] and r[0] == r[-1]
    np.testing.assert_allclose(en.exceedance(env, beta, r), 0.0, atol=1e-12)
    np.testing.assert_array_equal(en.inside(env, 1.01 * beta, 1.01 * r), False)
    np.testing.assert_array_equal(en.inside(env, 0.99 * beta, 0.99 * r), True)


@pytest.mark.parametrize("smaller", [dict(vx=30.0, mu=0.9), dict(vx=20.0, mu=0.4)])
def test_envelope_shrinks_with_speed_and_with_low_friction(smaller):
    v = load_vehicle("chevrolet_equinox")
    big = en.envelope(v, 20.0, 0.9)
    small = en.envelope(v, **smaller)
    assert small.r_max < big.r_max
    assert small.tan_alpha_sl_r <= big.tan_alpha_sl_r


def test_plot_lines_follow_eq_6_2_and_6_3():
    env = en.envelope(load_vehicle("c_class"), 22.0, 0.7)
    lines = en.lines(env, delta=0.05)
    assert set(lines) == {"r_max", "r_min", "rear_max", "rear_min", "front_max", "front_min"}
    beta, r = lines["rear_max"]
    np.testing.assert_allclose(beta - env.b * r / env.vx, env.tan_alpha_sl_r, rtol=1e-12)
    beta, r = lines["front_min"]
    np.testing.assert_allclose(beta + env.a * r / env.vx, np.tan(0.05 - env.alpha_sl_f), rtol=1e-12)
    np.testing.assert_array_equal(lines["r_max"][1], env.r_max)
    assert np.max(np.abs(lines["rear_min"][1])) == pytest.approx(1.5 * env.r_max)


@pytest.mark.parametrize("vx, mu", [(0.0, 0.5), (-3.0, 0.5), (20.0, 0.0)])  # columns: vx (m/s), mu
def test_impossible_speed_or_friction_is_refused(vx, mu):
    with pytest.raises(ValueError):
        en.envelope(load_vehicle("c_class"), vx, mu)
