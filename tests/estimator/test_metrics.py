import math

import numpy as np
import pandas as pd
import pytest

from velheal.estimator.metrics import evaluate, kinematic_residual, kinematic_residual_rms


def test_evaluate_matches_hand_computed_figures():
    frame = pd.DataFrame({"estimate": [0.0, 1.0, 2.0, 4.0, 9.0], "lower": [-1, 0.5, 2.5, 3.0, 0],
                          "upper": [1, 1.5, 3.0, 5.0, 0], "valid": [True, True, True, True, False]})
    m = evaluate([0.0, 1.0, 2.0, 3.0, 100.0], frame)
    assert m["n_points"] == 4
    assert m["rmse"] == pytest.approx(0.5)
    assert m["max_abs_err"] == pytest.approx(1.0)
    assert m["r2"] == pytest.approx(1 - 1 / 5)
    assert m["coverage"] == pytest.approx(0.75)


def test_nw_frames_have_no_coverage():
    frame = pd.DataFrame({"estimate": [1.0], "lower": [np.nan], "upper": [np.nan]})
    assert math.isnan(evaluate([1.0], frame)["coverage"])


def _kinematic_log(n: int = 800, dt: float = 0.025, seed: int = 0):
    """A motion whose a_y is the lateral kinematics of its vy, r and vx exactly (explicit Euler)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    vy = 0.4 * np.sin(0.9 * t) + 0.1 * np.sin(3.1 * t + 1.0)
    r = 0.3 * np.sin(0.7 * t + 0.2) + 0.01 * rng.normal(size=n)
    vx = 20.0 + 2.0 * np.sin(0.1 * t)
    ay = np.empty(n)
    ay[:-1] = np.diff(vy) / dt + r[:-1] * vx[:-1]
    ay[-1] = ay[-2]
    return vy, ay, r, vx


def test_kinematic_residual_is_zero_for_the_true_vy_and_ignores_offsets():
    vy, ay, r, vx = _kinematic_log()
    e = kinematic_residual(vy, ay, r, vx)
    assert np.isnan(e[-40:]).all() and np.isfinite(e[:-40]).all()
    assert np.nanmax(np.abs(e)) < 1e-12
    # a constant accelerometer offset (or bank) and a constant vy offset leave it unchanged
    assert kinematic_residual_rms(vy + 0.3, ay + 0.5, r, vx) < 1e-12


@pytest.mark.parametrize("label, wrong", [("too wide", lambda vy: 2.0 * vy), ("too narrow", lambda vy: 0.5 * vy),
                                          ("late by 0.25 s", lambda vy: np.concatenate((np.full(10, vy[0]), vy[:-10])))])
def test_kinematic_residual_sees_a_wrong_vy_without_its_truth(label, wrong):
    vy, ay, r, vx = _kinematic_log()
    bad = wrong(vy)
    # of the order of the estimate's own error over a window, though only the IMU and the estimate are read
    err = np.sqrt(np.mean((bad[40:] - bad[:-40] - (vy[40:] - vy[:-40])) ** 2))
    assert kinematic_residual_rms(bad, ay, r, vx) == pytest.approx(err, rel=0.05)
    assert kinematic_residual_rms(bad, ay, r, vx) > 0.05


def test_kinematic_residual_leaves_out_windows_over_missing_samples():
    vy, ay, r, vx = _kinematic_log()
    vy = vy.copy()
    vy[300] = np.nan
    e = kinematic_residual(vy, ay, r, vx)
    assert np.isnan(e[260:301]).all() and np.isfinite(e[:260]).all() and np.isfinite(e[301:-40]).all()
    with pytest.raises(ValueError, match="yaw_rate 3"):
        kinematic_residual(vy, ay, r[:3], vx)
