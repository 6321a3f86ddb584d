"""Gasser–Müller kernel regression and its first derivative, univariate (thesis section 3.3, eq. 3.8).

With a Gaussian kernel of bandwidth h the cell integrals of eq. 3.8 are closed-form:
W_i(x) = Phi((x - s_{i-1})/h) - Phi((x - s_i)/h), and dW_i/dx = (phi((x - s_{i-1})/h) - phi((x - s_i)/h))/h,
where s_i are the midpoints between sample times (s_0, s_n half a step outside the data).
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


def _cells(t: np.ndarray) -> np.ndarray:
    if t.ndim != 1 or len(t) < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("gasser_muller: sample positions must be 1-D, at least 2, strictly increasing")
    mid = 0.5 * (t[1:] + t[:-1])
    return np.concatenate([[t[0] - (mid[0] - t[0])], mid, [t[-1] + (t[-1] - mid[-1])]])


def gasser_muller_weights(t: np.ndarray, x: np.ndarray, bandwidth: float, deriv: int = 0) -> np.ndarray:
    """Linear weights (shape (len(x), len(t))) with estimate = weights @ y.

    ``deriv=0``: eq. 3.8, sum_i y_i W_i(x) / sum_i W_i(x). ``deriv=1``: its exact x-derivative (quotient rule).
    """
    if bandwidth <= 0:
        raise ValueError(f"gasser_muller: bandwidth must be positive, got {bandwidth}")
    if deriv not in (0, 1):
        raise ValueError(f"gasser_muller: deriv must be 0 or 1, got {deriv}")
    t = np.asarray(t, dtype=float)
    x = np.atleast_1d(np.asarray(x, dtype=float))
    s = _cells(t)
    z = (x[:, None] - s[None, :]) / bandwidth  # shape (m, n+1)
    w = ndtr(z[:, :-1]) - ndtr(z[:, 1:])  # W_i, shape (m, n)
    d = w.sum(axis=1, keepdims=True)
    if deriv == 0:
        return w / d
    phi = _INV_SQRT_2PI * np.exp(-0.5 * z * z)
    dw = (phi[:, :-1] - phi[:, 1:]) / bandwidth
    dd = dw.sum(axis=1, keepdims=True)
    return (dw * d - w * dd) / (d * d)


def gasser_muller(t, y, x, bandwidth: float, deriv: int = 0) -> np.ndarray:
    """Gasser–Müller estimate (deriv=0) or derivative (deriv=1) of y(t) at positions x."""
    y = np.asarray(y, dtype=float)
    return gasser_muller_weights(t, x, bandwidth, deriv) @ y


def causal_derivative_weights(bandwidth_s: float, window_steps: int, dt_s: float) -> np.ndarray:
    """Weights w (shape (window_steps,)) with dy/dt ~ sum_j w[j] y_{k-j}, from the last ``window_steps`` samples.

    The derivative is evaluated at the centre of the window, i.e. delayed by (window_steps - 1) dt / 2, as the
    thesis's 3-step difference is delayed by 1.5 dt. The weights are rescaled so that a ramp is differentiated
    exactly (the finite window truncates the kernel).
    """
    if window_steps < 2:
        raise ValueError("causal_derivative_weights: window_steps must be >= 2")
    t = -dt_s * np.arange(window_steps)[::-1]
    w = gasser_muller_weights(t, np.array([t[0] / 2.0]), bandwidth_s, deriv=1)[0]
    w = w / (w @ t)
    return w[::-1].copy()


__all__ = ["causal_derivative_weights", "gasser_muller", "gasser_muller_weights"]
