"""Properties of the Fiala tire (models.tire) and of its compiled twin in the simulator kernel."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from velheal.models.tire import (V_REG_MPS, alpha_sl, brush_magnitude, fiala_combined, fiala_lateral,
                                 load_sensitive_mu, slips)
from velheal.sim.kernel import _fiala, _tire_mu

C_ALPHA = 80e3
C_KAPPA = 100e3
FZ = 5000.0

loads = st.floats(100.0, 12000.0)
frictions = st.floats(0.1, 1.2)
angles = st.floats(-0.6, 0.6)
ratios = st.floats(-1.0, 1.0)


@given(angles, loads, frictions)
def test_lateral_force_is_odd_in_slip_angle(alpha, fz, mu):
    assert fiala_lateral(alpha, fz, mu, C_ALPHA) == pytest.approx(-fiala_lateral(-alpha, fz, mu, C_ALPHA),
                                                                  abs=1e-9)


@pytest.mark.parametrize("mu", [0.3, 0.9])
def test_slope_at_origin_is_cornering_stiffness(mu):
    h = 1e-7
    slope = -(fiala_lateral(h, FZ, mu, C_ALPHA) - fiala_lateral(-h, FZ, mu, C_ALPHA)) / (2 * h)
    assert slope == pytest.approx(C_ALPHA, rel=1e-5)


@given(angles, loads, frictions)
def test_lateral_force_never_exceeds_friction_limit(alpha, fz, mu):
    assert abs(fiala_lateral(alpha, fz, mu, C_ALPHA)) <= mu * fz * (1 + 1e-12)


@pytest.mark.parametrize("mu", [0.3, 0.6, 1.0])
def test_saturation_reached_continuously_at_alpha_sl(mu):
    a_sl = float(alpha_sl(mu, FZ, C_ALPHA))
    assert math.tan(a_sl) == pytest.approx(3 * mu * FZ / C_ALPHA)
    eps = 1e-6
    below = fiala_lateral(a_sl - eps, FZ, mu, C_ALPHA)
    above = fiala_lateral(a_sl + eps, FZ, mu, C_ALPHA)
    assert below == pytest.approx(-mu * FZ, rel=1e-6)
    assert above == pytest.approx(-mu * FZ, rel=1e-9)
    # C1: the slope vanishes at the peak from below
    slope = (fiala_lateral(a_sl - 2e-4, FZ, mu, C_ALPHA) - fiala_lateral(a_sl - 1e-4, FZ, mu, C_ALPHA)) / 1e-4
    assert abs(slope) < 1e-3 * C_ALPHA


def test_lateral_force_is_monotone_up_to_the_peak():
    a = np.linspace(0.0, float(alpha_sl(0.8, FZ, C_ALPHA)), 200)
    fy = fiala_lateral(a, FZ, 0.8, C_ALPHA)
    assert np.all(np.diff(fy) < 0)


@given(ratios, angles, loads, frictions)
def test_combined_force_inside_friction_circle(kappa, alpha, fz, mu):
    fx, fy = fiala_combined(kappa, alpha, fz, mu, C_KAPPA, C_ALPHA)
    assert math.hypot(float(fx), float(fy)) <= mu * fz * (1 + 1e-12)


@given(angles, loads, frictions)
def test_combined_reduces_to_pure_lateral_without_longitudinal_slip(alpha, fz, mu):
    fx, fy = fiala_combined(0.0, alpha, fz, mu, C_KAPPA, C_ALPHA)
    assert float(fx) == 0.0
    assert float(fy) == pytest.approx(float(fiala_lateral(alpha, fz, mu, C_ALPHA)), rel=1e-9, abs=1e-9)


def test_longitudinal_slip_takes_lateral_capacity():
    _, fy_pure = fiala_combined(0.0, 0.05, FZ, 0.9, C_KAPPA, C_ALPHA)
    _, fy_braking = fiala_combined(-0.1, 0.05, FZ, 0.9, C_KAPPA, C_ALPHA)
    assert abs(float(fy_braking)) < 0.8 * abs(float(fy_pure))


def test_zero_load_gives_zero_force():
    fx, fy = fiala_combined(0.3, 0.2, 0.0, 0.9, C_KAPPA, C_ALPHA)
    assert float(fx) == 0.0 and float(fy) == 0.0


def test_slips_are_finite_and_bounded_at_standstill():
    kappa, alpha = slips(np.array([0.0, 1e-9, -1e-9]), np.array([0.0, 1e-3, -1e-3]), np.array([0.0, 3.0, -3.0]),
                         0.3)
    assert np.all(np.isfinite(kappa)) and np.all(np.isfinite(alpha))
    assert np.all(np.abs(kappa) <= 0.3 * 3.0 / V_REG_MPS + 1e-12)


@settings(max_examples=300)
@given(ratios, angles, loads, frictions)
def test_compiled_kernel_equals_numpy_reference(kappa, alpha, fz, mu):
    fx_ref, fy_ref = fiala_combined(kappa, alpha, fz, mu, C_KAPPA, C_ALPHA)
    fx, fy, _ = _fiala(kappa, math.tan(alpha), fz, mu, C_KAPPA, C_ALPHA)
    assert fx == pytest.approx(float(fx_ref), rel=1e-12, abs=1e-9)
    assert fy == pytest.approx(float(fy_ref), rel=1e-12, abs=1e-9)


# --- shape n of the brush curve, and load-sensitive friction ------------------------------------------------
shapes = st.floats(1.2, 6.0)


@pytest.mark.parametrize("shape", [1.2, 1.5, 2.0, 4.0, 6.0])
def test_every_shape_keeps_the_cornering_stiffness_and_the_friction_limit(shape):
    h = 1e-7
    slope = -(fiala_lateral(h, FZ, 0.8, C_ALPHA, shape) - fiala_lateral(-h, FZ, 0.8, C_ALPHA, shape)) / (2 * h)
    assert slope == pytest.approx(C_ALPHA, rel=1e-5)
    a_sl = float(alpha_sl(0.8, FZ, C_ALPHA, shape))
    assert math.tan(a_sl) == pytest.approx(shape * 0.8 * FZ / C_ALPHA)
    assert fiala_lateral(a_sl * (1 - 1e-7), FZ, 0.8, C_ALPHA, shape) == pytest.approx(-0.8 * FZ, rel=1e-5)
    a = np.linspace(0.0, a_sl, 300)
    assert np.all(np.diff(fiala_lateral(a, FZ, 0.8, C_ALPHA, shape)) < 0)


def test_shape_three_is_fialas_curve_and_a_lower_shape_rises_faster():
    a = np.radians(np.linspace(0.2, 6.0, 30))
    # n = 3 through the general formula equals Fiala's polynomial
    s = C_ALPHA * np.tan(a) / (3 * 0.9 * FZ)
    np.testing.assert_allclose(-0.9 * FZ * brush_magnitude(s, 3.0), fiala_lateral(a, FZ, 0.9, C_ALPHA), rtol=1e-12)
    # the small-slip droop (n - 1) / (2 n) C^2 a^2 / (mu F_z) shrinks with n: more force at any slip below the peak
    f2, f3 = (np.abs(fiala_lateral(a, FZ, 0.9, C_ALPHA, n)) for n in (2.0, 3.0))
    below = a < float(alpha_sl(0.9, FZ, C_ALPHA, 2.0))
    assert np.all(f2[below] > f3[below])
    small = 1e-3
    droop = C_ALPHA * math.tan(small) - abs(float(fiala_lateral(small, FZ, 0.9, C_ALPHA, 2.0)))
    assert droop == pytest.approx(0.25 * (C_ALPHA * small) ** 2 / (0.9 * FZ), rel=2e-2)


@settings(max_examples=300)
@given(ratios, angles, loads, frictions, shapes)
def test_compiled_kernel_equals_numpy_reference_for_any_shape(kappa, alpha, fz, mu, shape):
    fx_ref, fy_ref = fiala_combined(kappa, alpha, fz, mu, C_KAPPA, C_ALPHA, shape)
    fx, fy, _ = _fiala(kappa, math.tan(alpha), fz, mu, C_KAPPA, C_ALPHA, shape)
    assert fx == pytest.approx(float(fx_ref), rel=1e-9, abs=1e-9)
    assert fy == pytest.approx(float(fy_ref), rel=1e-9, abs=1e-9)
    assert math.hypot(fx, fy) <= mu * fz * (1 + 1e-12)


@given(st.floats(0.0, 0.6), st.floats(0.0, 3.0), frictions)
def test_load_sensitive_friction_is_the_road_friction_at_static_load_and_falls_with_load(k, load_ratio, mu):
    fz_s = 4000.0
    assert float(load_sensitive_mu(mu, fz_s, fz_s, k)) == pytest.approx(mu)
    m = float(load_sensitive_mu(mu, load_ratio * fz_s, fz_s, k))
    expected = min(max(mu * (1 - k * (load_ratio - 1)), 0.1 * mu), (1 + k) * mu)
    assert m == pytest.approx(expected)
    assert _tire_mu(mu, load_ratio * fz_s, fz_s, k) == pytest.approx(m, rel=1e-12)
    if k > 1e-3 and load_ratio > 1.01:
        assert m < mu


couplings = st.floats(0.0, 1.5)


@settings(max_examples=300)
@given(ratios, angles, loads, frictions, st.sampled_from([1.5, 3.0]), couplings)
def test_compiled_kernel_equals_numpy_reference_for_any_coupling(kappa, alpha, fz, mu, shape, coupling):
    fx_ref, fy_ref = fiala_combined(kappa, alpha, fz, mu, C_KAPPA, C_ALPHA, shape, coupling)
    fx, fy, _ = _fiala(kappa, math.tan(alpha), fz, mu, C_KAPPA, C_ALPHA, shape, coupling)
    assert fx == pytest.approx(float(fx_ref), rel=1e-9, abs=1e-9)
    assert fy == pytest.approx(float(fy_ref), rel=1e-9, abs=1e-9)
    assert math.hypot(fx, fy) <= mu * fz * (1 + 1e-12)


@given(angles, ratios, loads, frictions, couplings)
def test_pure_slip_is_the_same_curve_for_every_coupling(alpha, kappa, fz, mu, coupling):
    for k, a in ((0.0, alpha), (kappa, 0.0)):
        fx, fy = fiala_combined(k, a, fz, mu, C_KAPPA, C_ALPHA, 3.0, coupling)
        fx1, fy1 = fiala_combined(k, a, fz, mu, C_KAPPA, C_ALPHA)
        assert float(fx) == pytest.approx(float(fx1), rel=1e-9, abs=1e-9)
        assert float(fy) == pytest.approx(float(fy1), rel=1e-9, abs=1e-9)


def test_the_isotropic_combination_takes_a_braking_tires_stiffness_by_its_friction_use():
    """Theory (module text): braking at 44 % of mu F_z, s_x solves 1 - (1 - s)^3 = 0.44, and the lateral
    stiffness keeps 1 - s_x + s_x^2 / 3 = 0.834 of its value; with coupling 0 it keeps all of it."""
    mu, small = 0.6, 1e-4
    s_x = 1.0 - 0.56 ** (1.0 / 3.0)
    kappa = -s_x * 3.0 * mu * FZ / C_KAPPA
    fx, _ = fiala_combined(kappa, 0.0, FZ, mu, C_KAPPA, C_ALPHA)
    assert float(fx) == pytest.approx(-0.44 * mu * FZ, rel=1e-9)
    for coupling, kept in ((1.0, 1.0 - s_x + s_x ** 2 / 3.0), (0.0, 1.0)):
        _, fy = fiala_combined(kappa, small, FZ, mu, C_KAPPA, C_ALPHA, 3.0, coupling)
        assert abs(float(fy)) / (C_ALPHA * math.tan(small)) == pytest.approx(kept, rel=1e-3)
    assert 1.0 - s_x + s_x ** 2 / 3.0 == pytest.approx(0.834, abs=1e-3)


def test_weaker_coupling_leaves_a_braking_tire_more_lateral_force_up_to_the_friction_circle():
    lateral = [abs(float(fiala_combined(-0.03, 0.04, FZ, 0.8, C_KAPPA, C_ALPHA, 3.0, c)[1]))
               for c in (1.0, 0.75, 0.5, 0.25, 0.0)]
    assert all(b > a for a, b in itertools.pairwise(lateral))
    fx, fy = fiala_combined(-0.3, 0.3, FZ, 0.8, C_KAPPA, C_ALPHA, 3.0, 0.0)  # both saturated: on the circle
    assert math.hypot(float(fx), float(fy)) == pytest.approx(0.8 * FZ, rel=1e-12)
