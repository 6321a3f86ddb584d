"""Properties of the Fiala tire (models.tire) and of its compiled twin in the simulator kernel."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from velheal.models.tire import V_REG_MPS, alpha_sl, fiala_combined, fiala_lateral, slips
from velheal.sim.kernel import _fiala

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
