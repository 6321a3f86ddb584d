"""Accuracy figures of an estimate against the truth, shared by ``velheal estimate`` and ``velheal compare``."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd


def evaluate(truth, estimate_frame: pd.DataFrame) -> dict:
    """RMSE, r^2, max |error| (units of the target), points used, and 95 % interval coverage.

    ``truth``: array-like (shape (n,)) aligned with the rows of ``estimate_frame`` (columns ``estimate``, and
    optionally ``valid``, ``lower``, ``upper``). Rows that are invalid or have a non-finite truth or estimate
    are left out. ``coverage`` is the fraction of those rows with lower <= truth <= upper among rows with a
    finite interval (NaN when there is none, e.g. NW). When the frame carries ``attrs['elapsed_s']`` the dict
    also has ``total_s`` and ``per_point_ms``.
    """
    y = np.asarray(truth, dtype=float).reshape(-1)
    est = estimate_frame["estimate"].to_numpy(dtype=float)
    if len(y) != len(est):
        raise ValueError(f"evaluate: truth has {len(y)} values, estimate frame {len(est)} rows")
    keep = np.isfinite(y) & np.isfinite(est)
    if "valid" in estimate_frame.columns:
        keep &= estimate_frame["valid"].to_numpy(dtype=bool)
    n = int(keep.sum())
    out = {"rmse": math.nan, "r2": math.nan, "max_abs_err": math.nan, "n_points": n, "coverage": math.nan}
    if n:
        err = est[keep] - y[keep]
        ss_res = float(err @ err)
        yc = y[keep] - y[keep].mean()
        ss_tot = float(yc @ yc)
        out["rmse"] = math.sqrt(ss_res / n)
        out["r2"] = 1.0 - ss_res / ss_tot if ss_tot > 0 else math.nan
        out["max_abs_err"] = float(np.abs(err).max())
        if {"lower", "upper"} <= set(estimate_frame.columns):
            lo = estimate_frame["lower"].to_numpy(dtype=float)[keep]
            hi = estimate_frame["upper"].to_numpy(dtype=float)[keep]
            has = np.isfinite(lo) & np.isfinite(hi)
            if has.any():
                yy = y[keep][has]
                out["coverage"] = float(((lo[has] <= yy) & (yy <= hi[has])).mean())
    elapsed = estimate_frame.attrs.get("elapsed_s")
    if elapsed is not None:
        out["total_s"] = float(elapsed)
        out["per_point_ms"] = 1e3 * float(elapsed) / max(len(est), 1)
    return out


def kinematic_residual(vy, ay_mps2, yaw_rate_radps, vx_mps, *, window_s: float = 1.0, dt_s: float = 0.025
                       ) -> np.ndarray:
    """How far a vy estimate is from the IMU's kinematics, without its truth: per window of ``window_s``
    starting at each sample, e_i = vy[i+k] - vy[i] - dt sum_{j=i}^{i+k-1} (a_y,j - r_j vx_j) (m/s; the lateral
    kinematics vy' = a_y - r vx integrated as the fused filter predicts), less the mean over all windows (a
    constant accelerometer offset or road bank adds the same to every window). A true vy leaves only the
    sensors' errors; an estimate whose swings are too wide, too narrow or late leaves more.

    Inputs: arrays of shape (n,) at ``dt_s``. Returns shape (n,): NaN for the last k samples and for windows
    that touch a non-finite value."""
    vy, ay, r, vx = (np.asarray(a, dtype=float).reshape(-1) for a in (vy, ay_mps2, yaw_rate_radps, vx_mps))
    n = len(vy)
    if not len(ay) == len(r) == len(vx) == n:
        raise ValueError(f"kinematic_residual: vy has {n} values, ay {len(ay)}, yaw_rate {len(r)}, vx {len(vx)}")
    if not (window_s > 0 and dt_s > 0):
        raise ValueError("kinematic_residual: window_s and dt_s must be positive")
    k = max(1, int(round(window_s / dt_s)))
    out = np.full(n, np.nan)
    if n <= k:
        return out
    rate = ay - r * vx
    bad = ~(np.isfinite(rate) & np.isfinite(vy))
    c = np.concatenate(([0.0], np.cumsum(np.where(bad, 0.0, rate)) * dt_s))
    nbad = np.concatenate(([0], np.cumsum(bad)))
    e = vy[k:] - vy[:-k] - (c[k:n] - c[:n - k])
    e[(nbad[k + 1:n + 1] - nbad[:n - k]) > 0] = np.nan  # a window over samples i..i+k with a bad value
    ok = np.isfinite(e)
    if ok.any():
        e[ok] -= e[ok].mean()
    out[:n - k] = e
    return out


def kinematic_residual_rms(vy, ay_mps2, yaw_rate_radps, vx_mps, *, window_s: float = 1.0,
                           dt_s: float = 0.025) -> float:
    """RMS of :func:`kinematic_residual` over its finite windows (m/s; NaN when there is none)."""
    e = kinematic_residual(vy, ay_mps2, yaw_rate_radps, vx_mps, window_s=window_s, dt_s=dt_s)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if len(e) else math.nan


__all__ = ["evaluate", "kinematic_residual", "kinematic_residual_rms"]
