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


__all__ = ["evaluate"]
