"""One code path from a logged test to estimates and their metrics, shared by ``estimate`` and ``compare``.

Methods: ``nw`` and ``gpr`` (the kernel estimators on a reference store), ``kf`` (the model-based
baselines, no store: a linear bicycle-model Kalman filter for vy, the wheel-speed estimate for vx) and ``fused``
(``estimator.fused``: IMU kinematics corrected by the wheels, the bicycle model and a kernel, ``--kernel nw|gpr``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from velheal.atomic import replacing
from velheal.estimator import KernelEstimator, ReferenceStore, evaluate
from velheal.estimator.arbiter import ARBITER_COLUMNS, StoreArbiter
from velheal.estimator.core import OUTPUT_COLUMNS
from velheal.estimator.fused import DEFAULT_KERNEL, FUSED_COLUMNS, FusedEstimator
from velheal.healing.constants import vehicle_constants
from velheal.models.logio import ESTIMATION_COLUMNS, LoggedTest
from velheal.models.observers import BicycleKalmanFilter, WheelSpeedVx

METHODS = ("nw", "gpr", "kf", "fused")
KERNELS = ("nw", "gpr")
TARGETS = ("vx", "vy")


@dataclass
class Estimation:
    frame: pd.DataFrame  # OUTPUT_COLUMNS, one row per sample
    total_s: float
    method: str
    target: str
    features: dict[int, np.ndarray] | None = None  # nw/gpr with keep_features: the query features by row

    @property
    def per_point_ms(self) -> float:
        return 1e3 * self.total_s / max(len(self.frame), 1)


def fitted_estimator(store: ReferenceStore, target: str, method: str, config: str = "default",
                     kernel: str = DEFAULT_KERNEL, healed: tuple[ReferenceStore, ...] = (), *,
                     kinematic_feedback: float = 0.0) -> KernelEstimator | FusedEstimator | StoreArbiter:
    """A fitted estimator for nw/gpr (``target``'s kernel) or fused (the vy ``kernel`` inside the filter).
    ``healed`` stores (nw/gpr vy, or fused): ``store`` is the base store, and the (kernel's) vy is a healed store's
    only where it follows the kinematics better (:class:`~velheal.estimator.arbiter.StoreArbiter`).
    ``kinematic_feedback``: nw/gpr vy, the weight of the kinematics in the previous vy fed back (estimator.core)."""
    overrides = {"kinematic_feedback": float(kinematic_feedback)} if kinematic_feedback else {}
    if overrides and (method not in KERNELS or target != "vy"):
        raise ValueError(f"kinematic feedback is a setting of nw/gpr vy estimates, not of {method} {target}")
    if method == "fused":
        return FusedEstimator(kernel, config).fit(store, healed)
    if healed:
        if method not in KERNELS or target != "vy":
            raise ValueError(f"healed stores are arbitrated for nw/gpr vy estimates or fused, not {method} {target}")
        return StoreArbiter(target, method, config, **overrides).fit(store, list(healed))
    return KernelEstimator(target, method, config, **overrides).fit(store)


def run_estimation(test: LoggedTest, target: str, method: str,
                   estimator: KernelEstimator | FusedEstimator | StoreArbiter | None = None, *,
                   keep_features: bool = False) -> Estimation:
    """Estimate ``target`` on every sample of ``test`` with ``method`` (``estimator`` fitted for nw/gpr/fused).
    ``keep_features`` (a :class:`KernelEstimator`): the result also holds each sample's query features."""
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    frame = test.frame
    if method == "kf":
        observer = BicycleKalmanFilter(test.vehicle) if target == "vy" else WheelSpeedVx(test.vehicle)
        started = time.perf_counter()
        est = np.asarray(observer.run(frame), dtype=float)
        total = time.perf_counter() - started
        valid = np.isfinite(est)
        out = pd.DataFrame({"t": frame["t"].to_numpy(dtype=float), "estimate": est, "lower": np.nan,
                            "upper": np.nan, "n_ellipsoid": 0, "n_used": 0, "valid": valid,
                            "extrapolating": False, "reason": np.where(valid, "", "kf: non-finite estimate")})
        return Estimation(out, total, method, target)
    if estimator is None:
        raise ValueError(f"method {method!r} needs a fitted estimator (a reference store)")
    if method == "fused":
        out = estimator.predict(frame, vehicle_constants(test.vehicle), target=target,
                                axle_stiffness_n_per_rad=test.vehicle.axle_cornering_stiffness)
        return Estimation(out, float(out.attrs["elapsed_s"]), method, target)
    features = {} if keep_features and isinstance(estimator, KernelEstimator) else None
    out = (estimator.predict(frame, vehicle_constants(test.vehicle), features=features) if features is not None
           else estimator.predict(frame, vehicle_constants(test.vehicle)))
    return Estimation(out, float(out.attrs.get("elapsed_s", math.nan)), method, target, features)


def failure_summary(frame: pd.DataFrame) -> str:
    """One line naming how many samples of an estimate file are invalid and why ("" when none is)."""
    bad = frame.loc[~frame["valid"].to_numpy(dtype=bool), "reason"]
    if not len(bad):
        return ""
    counts = bad.fillna("").replace("", "unknown").value_counts()
    return (f"{len(bad)} of {len(frame)} samples invalid: "
            + "; ".join(f"{reason} ({n})" for reason, n in counts.items()))


def metrics_of(test: LoggedTest, estimation: Estimation) -> dict:
    """The thesis's table row: test points, total run time, per-estimate time, RMSE, r^2, max error (+ coverage)."""
    truth = test.frame[estimation.target].to_numpy(dtype=float)
    m = evaluate(truth, estimation.frame)
    m.update(total_s=estimation.total_s, per_point_ms=estimation.per_point_ms)
    return m


def write_estimate(path: Path, estimation: Estimation) -> Path:
    """Atomic Parquet write of the contract's estimate file."""
    extra = [c for c in (*FUSED_COLUMNS, *ARBITER_COLUMNS) if c not in OUTPUT_COLUMNS]
    cols = list(OUTPUT_COLUMNS) + [c for c in dict.fromkeys(extra) if c in estimation.frame.columns]
    with replacing(path) as fh:
        estimation.frame[cols].to_parquet(fh, index=False)
    return path


REQUIRED = ESTIMATION_COLUMNS

__all__ = [
    "KERNELS",
    "METHODS",
    "REQUIRED",
    "TARGETS",
    "Estimation",
    "failure_summary",
    "fitted_estimator",
    "metrics_of",
    "run_estimation",
    "write_estimate",
]
