"""Linear single-track model (models.bicycle): eq. 4.3-4.4 against hand values and the model's properties."""

import numpy as np
import pytest

from velheal.models import bicycle as bi
from velheal.models.logio import load_vehicle, preset_names

# m 1000 kg, I_z 1000 kg m^2, a = b = 1 m, C_f = C_r = 50 kN/rad: neutral steer, every entry by hand
HAND = bi.BicycleParams(m=1000.0, iz=1000.0, a=1.0, b=1.0, c_f=50e3, c_r=50e3)


def test_state_matrices_match_hand_values_of_eq_4_4():
    A, B = bi.state_matrices(HAND, 10.0)
    # -(Cf+Cr)/(u m) = -10, -(u + (aCf-bCr)/(u m)) = -10, -(aCf-bCr)/(u Iz) = 0, -(a^2Cf+b^2Cr)/(u Iz) = -10
    np.testing.assert_allclose(A, [[-10.0, -10.0], [0.0, -10.0]], rtol=1e-15)
    np.testing.assert_allclose(B, [[50.0], [50.0]], rtol=1e-15)


def test_state_matrices_broadcast_over_speed_samples():
    u = np.array([[5.0, 10.0, 20.0], [30.0, 40.0, 50.0]])
    A, B = bi.state_matrices(HAND, u)
    assert A.shape == (2, 3, 2, 2) and B.shape == (2, 3, 2, 1)
    A1, B1 = bi.state_matrices(HAND, 30.0)
    np.testing.assert_array_equal(A[1, 0], A1)
    np.testing.assert_array_equal(B[1, 0], B1)


@pytest.mark.parametrize("name", preset_names())
def test_steady_state_is_the_equilibrium_of_eq_4_4(name):
    v = load_vehicle(name)
    u = np.array([5.0, 15.0, 25.0, 40.0])
    delta = 0.02
    A, B = bi.state_matrices(v, u)
    x = np.stack([bi.steady_state_vy(v, u, delta), bi.steady_state_yaw_gain(v, u) * delta], axis=-1)
    residual = np.einsum("nij,nj->ni", A, x) + B[..., 0] * delta
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)
    # in steady state the accelerometer reads u r (v_dot = 0)
    np.testing.assert_allclose(bi.lateral_acceleration(v, u, x[:, 0], x[:, 1], delta), u * x[:, 1], rtol=1e-12)


def test_yaw_gain_tends_to_u_over_l_as_understeer_vanishes():
    u, L = 25.0, HAND.wheelbase
    gaps = []
    for eps in (0.1, 0.01, 0.001):  # rear stiffness (1 + eps) C: K_us > 0 shrinking to 0
        p = bi.BicycleParams(m=HAND.m, iz=HAND.iz, a=HAND.a, b=HAND.b, c_f=HAND.c_f, c_r=HAND.c_r * (1 + eps))
        assert p.k_us > 0
        gap = u / L - bi.steady_state_yaw_gain(p, u)
        assert gap <= p.k_us * u * u / L * (u / L)  # 1 - 1/(1 + x) <= x with x = K_us u^2 / L
        gaps.append(gap)
    assert gaps[0] > gaps[1] > gaps[2] > 0
    assert gaps[2] < 5e-3 * u / L
    assert bi.steady_state_yaw_gain(HAND, u) == pytest.approx(u / L, rel=1e-15)


def test_understeer_gain_is_half_the_kinematic_at_the_characteristic_speed():
    v = load_vehicle("c_class_hatchback")  # front-heavy fwd: clearly understeering
    k = v.understeer_gradient_rad_per_mps2
    assert k > 0
    u_ch = np.sqrt(v.wheelbase_m / k)
    assert bi.steady_state_yaw_gain(v, u_ch) == pytest.approx(0.5 * u_ch / v.wheelbase_m, rel=1e-12)


def test_steady_state_is_odd_in_delta():
    v = load_vehicle("chevrolet_equinox")
    u, d = 22.0, np.array([0.001, 0.01, 0.05])
    np.testing.assert_array_equal(bi.steady_state_vy(v, u, -d), -bi.steady_state_vy(v, u, d))
    af, ar = bi.slip_angles(v, u, 0.3, 0.2, d)
    af_m, ar_m = bi.slip_angles(v, u, -0.3, -0.2, -d)
    np.testing.assert_array_equal(af_m, -af)
    np.testing.assert_array_equal(ar_m, -ar)


def test_slip_angles_match_eq_4_3_by_hand():
    af, ar = bi.slip_angles(HAND, 10.0, 0.5, 0.2, 0.1)
    assert af == pytest.approx(0.1 - (0.5 + 1.0 * 0.2) / 10.0, rel=1e-15)  # 0.03
    assert ar == pytest.approx((1.0 * 0.2 - 0.5) / 10.0, rel=1e-15)  # -0.03


def test_derivatives_equal_the_state_matrices():
    v = load_vehicle("e_class")
    u, vy, r, d = 18.0, np.array([0.2, -0.4]), np.array([0.1, 0.3]), np.array([0.03, -0.01])
    A, B = bi.state_matrices(v, u)
    vd, rd = bi.derivatives(v, u, vy, r, d)
    expected = A @ np.stack([vy, r]) + B * d
    np.testing.assert_allclose(np.stack([vd, rd]), expected, rtol=1e-12)


def test_non_positive_speed_is_refused():
    with pytest.raises(ValueError, match="positive speed"):
        bi.state_matrices(HAND, np.array([10.0, 0.0]))
