"""Steering input profiles shared by the model tests and the planar-model tests."""

import numpy as np


def dlc(t, amp, t0=1.0, period=2.5, hold=1.0):
    """Double lane change steering (rad swa): one sine period, a hold, the opposite sine period."""
    s = np.zeros_like(t)
    for start, sign in ((t0, 1.0), (t0 + period + hold, -1.0)):
        m = (t >= start) & (t < start + period)
        s[m] = sign * amp * np.sin(2 * np.pi * (t[m] - start) / period)
    return s
