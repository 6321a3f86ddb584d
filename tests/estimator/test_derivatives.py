import numpy as np
import pytest

from velheal.estimator.derivatives import causal_derivative_weights, gasser_muller


def test_gasser_muller_derivative_matches_the_analytic_derivative():
    errors = []
    for dt in (0.05, 0.025, 0.0125):
        t = np.arange(0.0, 4.0, dt)
        y = np.sin(2.0 * t)
        x = np.linspace(1.0, 3.0, 50)
        est = gasser_muller(t, y, x, bandwidth=2 * dt, deriv=1)
        errors.append(np.abs(est - 2.0 * np.cos(2.0 * x)).max())
    assert errors[0] > errors[1] > errors[2]
    assert errors[-1] < 4e-3  # smoothing bias h^2 |y'''| / 2 = 2.5e-3


def test_gasser_muller_reproduces_a_line_inside_the_data():
    t = np.linspace(0.0, 1.0, 101)
    x = np.linspace(0.3, 0.7, 9)
    assert np.allclose(gasser_muller(t, 2.0 * t + 1.0, x, 0.03), 2.0 * x + 1.0, atol=1e-9)
    assert np.allclose(gasser_muller(t, 2.0 * t + 1.0, x, 0.03, deriv=1), 2.0, atol=1e-6)


def test_causal_weights_differentiate_a_ramp_and_ignore_a_constant():
    w = causal_derivative_weights(0.03, 7, 0.025)
    past = -0.025 * np.arange(7)  # y_{k-j} of y = t at t_k = 0
    assert w.sum() == pytest.approx(0.0, abs=1e-9)
    assert w @ past == pytest.approx(1.0, rel=1e-12)
    k = np.arange(40)
    y = np.sin(3.0 * 0.025 * k)
    est = np.array([w @ y[i::-1][:7] for i in range(6, 40)])
    delayed = 3.0 * np.cos(3.0 * 0.025 * (k[6:] - 3))  # evaluated at the window centre, 3 steps back
    assert np.abs(est - delayed).max() < 0.02  # smoothing bias, 0.7 % of the amplitude
