"""Nonlinear steady states with Fiala tires (models.steady_state, casadi): linear limit, friction limit, symmetry."""

import casadi as ca
import numpy as np
import pytest

from velheal.models import bicycle as bi
from velheal.models import steady_state as ss
from velheal.models.logio import load_vehicle, preset_names
from velheal.models.tire import fiala_lateral
from velheal.models.vehicle import G

KPH = 1 / 3.6


def test_casadi_fiala_equals_the_tire_reference_past_alpha_sl():
    alpha = ca.SX.sym("alpha")
    f = ca.Function("f", [alpha], [ss._fiala(alpha, 5000.0, 0.8, 9e4)])
    a = np.linspace(-0.5, 0.5, 1001)  # alpha_sl = atan(3 0.8 5000 / 9e4) = 0.13 rad
    np.testing.assert_allclose(np.asarray(f(a)).ravel(), fiala_lateral(-a, 5000.0, 0.8, 9e4), rtol=1e-12,
                               atol=1e-9)  # thesis sign: the force at alpha is the tire.py force at -alpha


@pytest.mark.parametrize("name", preset_names())
@pytest.mark.parametrize("mu", [0.5, 0.9])
def test_small_steer_matches_the_linear_bicycle_within_2_percent(name, mu):
    v = load_vehicle(name)
    u = 80 * KPH
    delta = 0.05 * mu * G / (u * bi.steady_state_yaw_gain(v, u))  # a_y of about 0.05 mu g
    _beta, r, ay = ss.steady_state(v, u, mu, delta)
    r_lin = bi.steady_state_yaw_gain(v, u) * delta
    assert r == pytest.approx(r_lin, rel=0.02)
    assert ay == pytest.approx(u * r_lin, rel=0.02)
    # vy is a difference of b r and u alpha_r: its tire-nonlinearity error grows with a_y; check it at 0.005 mu g
    d = delta / 10
    vy = u * np.tan(ss.steady_state(v, u, mu, d).beta)
    assert vy == pytest.approx(bi.steady_state_vy(v, u, d), rel=0.02)


# columns: vehicle preset, vx (kph), mu
LIMIT_CASES = [(n, vx, mu) for n in preset_names() for vx, mu in [(40, 0.4), (80, 0.6), (80, 0.9), (100, 0.8)]]


@pytest.mark.parametrize("name, vx_kph, mu", LIMIT_CASES)
@pytest.mark.parametrize("load_transfer", [False, True])
def test_limit_lateral_acceleration_lies_within_0p9_and_1p0_mu_g(name, vx_kph, mu, load_transfer):
    lim = ss.limit_state(load_vehicle(name), vx_kph * KPH, mu, load_transfer)
    assert 0.9 * mu * G <= lim.ay <= 1.0 * mu * G
    assert lim.delta > 0


@pytest.mark.parametrize("name", ["chevrolet_equinox", "c_class_hatchback", "e_class"])
def test_no_steady_state_past_the_limit_has_more_lateral_acceleration(name):
    v = load_vehicle(name)
    u, mu = 80 * KPH, 0.6
    lim = ss.limit_state(v, u, mu)
    d = np.linspace(0.2 * lim.delta, 4 * lim.delta, 120)
    ay = ss.steady_state(v, u, mu, d).ay
    assert np.all(np.isfinite(ay))  # the front saturates first: steady states go on existing
    assert np.max(ay) <= lim.ay * (1 + 1e-3)
    assert ay[-1] < lim.ay  # and a_y falls as mu g cos(delta) beyond


@pytest.mark.parametrize("name", preset_names())
def test_front_axle_saturates_first_with_static_loads(name):
    assert ss.limit_state(load_vehicle(name), 80 * KPH, 0.9).kind == "front"


def test_steady_state_is_odd_in_delta():
    v = load_vehicle("c_class")
    d = np.array([0.005, 0.02, 0.04, 0.08])
    pos = ss.steady_state(v, 70 * KPH, 0.7, d, load_transfer=True)
    neg = ss.steady_state(v, 70 * KPH, 0.7, -d, load_transfer=True)
    for p, n in zip(pos, neg):
        np.testing.assert_allclose(n, -p, rtol=1e-9, atol=1e-12)


def test_limit_steer_grows_with_friction_and_falls_with_speed():
    v = load_vehicle("chevrolet_equinox")
    assert ss.limit_steer(v, 80 * KPH, 0.6) < ss.limit_steer(v, 80 * KPH, 0.9)
    assert ss.limit_steer(v, 100 * KPH, 0.6) < ss.limit_steer(v, 60 * KPH, 0.6)


def test_nullclines_cross_at_the_steady_state():
    v = load_vehicle("chevrolet_equinox")
    u, mu, delta = 60 * KPH, 0.8, 0.03
    beta_ss, _r_ss, _ = ss.steady_state(v, u, mu, delta)
    beta_grid = np.linspace(-0.3, 0.3, 121)
    r_grid = np.linspace(-0.8, 0.8, 161)
    nc = ss.nullclines(v, u, mu, delta, beta_grid, r_grid)
    assert nc.beta_dot.shape == nc.r_dot.shape == (161, 121)
    ok = np.isfinite(nc.beta_vdot0)
    vd, _ = ss.derivatives(v, u, mu, delta, nc.beta_vdot0[ok], r_grid[ok])
    np.testing.assert_allclose(vd, 0.0, atol=1e-8)
    # where the two curves meet: interpolate beta(r) of v_dot = 0 at the r(beta) of r_dot = 0
    ok_r = np.isfinite(nc.r_rdot0)
    gap = np.interp(nc.r_rdot0[ok_r], r_grid[ok], nc.beta_vdot0[ok]) - beta_grid[ok_r]
    i = np.flatnonzero(np.diff(np.sign(gap)))[0]
    w = gap[i] / (gap[i] - gap[i + 1])
    beta_x = beta_grid[ok_r][i] + w * (beta_grid[ok_r][i + 1] - beta_grid[ok_r][i])
    assert beta_x == pytest.approx(float(beta_ss), abs=2e-4)


def test_past_the_fold_there_is_no_steady_state():
    # front-heavy car at 8 m/s with load transfer: v > 0, a_x = -v r < 0 unloads the rear, the branch folds
    v = load_vehicle("c_class_hatchback")
    lim = ss.limit_state(v, 8.0, 1.0, load_transfer=True)
    assert lim.kind in ("rear", "fold")
    ay = ss.steady_state(v, 8.0, 1.0, np.array([0.5, 0.99999, 1.01, 1.5]) * lim.delta, load_transfer=True).ay
    assert np.all(np.isfinite(ay[:2])) and np.all(np.isnan(ay[2:]))
    assert ay[1] == pytest.approx(lim.ay, rel=1e-2)


@pytest.mark.parametrize("vx_kph,mu", [(60, 0.6), (80, 0.9)])
def test_bisected_limit_agrees_with_the_exact_limit(vx_kph, mu):
    """The fallback bisection (used where the exact limit equations do not converge) finds the same angle as the
    exact solve, where that converges: two independent paths to one answer."""
    v = load_vehicle("chevrolet_equinox")
    vx = vx_kph / 3.6
    exact = ss.limit_state(v, vx, mu)
    start = 0.9 * exact.delta
    x0 = ss.steady_state(v, vx, mu, start)
    x = np.array([vx * np.tan(float(x0.beta)), float(x0.r)])
    fns = ss._functions(v, vx, mu, False)
    d_bisect, _ = ss._bisect_limit(fns, x, start, 1.1 * exact.delta)
    assert d_bisect == pytest.approx(exact.delta, rel=1e-6)
