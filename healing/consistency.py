"""Healing that does no harm on the car's own logs: the kinematic check (``heal --check-log``).

A simulator that has not met the car (on the real Stanford run the calibrated car's replay is 1.4 m/s^2 of
a_y away from the log) gives generated rows whose v_y is not the car's; admitted, they pull the kernel off
where the car actually drives. Whether they do can be seen without the car's v_y: a right v_y estimate obeys
the lateral kinematics the IMU measures, vy' = a_y - r vx, up to the sensors' errors, and a wrong one does not
(:func:`~velheal.estimator.metrics.kinematic_residual`; on the Stanford run it ranks base, healed and ``kf`` as
their true errors do, and on the shipped logs it ranks each kernel's stores so). So the check estimates each of
the car's logs (measured channels only, its ``vy`` column never read) with the default NW on the base store and
on the base store plus one source's admitted rows (``regen``, ``manifold``); a source that leaves any check log's
residual above ``tolerance`` times the base's is refused whole: its rows come from one simulated car, and where
they are wrong on the car's logs they are no more to be trusted elsewhere. (Refusing only the rows an estimate
used where it went wrong does not work: a wrong v_y level is inconsistent with the kinematics only while it
builds up, not while it holds, and the rows that hold it stay.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from velheal.estimator import KernelEstimator, ReferenceStore
from velheal.estimator.features import DT_S
from velheal.estimator.metrics import kinematic_residual_rms
from velheal.models.logio import LoggedTest

from .constants import vehicle_constants


@dataclass(frozen=True)
class CheckSettings:
    """``tolerance``: a source is refused when, with its rows, a check log's kinematic residual exceeds this
    times the base store's (1.1: the 10 % of harm issue 11 allows a normal log); ``window_s``: the residual's
    integration window."""

    tolerance: float = 1.1
    window_s: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.tolerance) and self.tolerance >= 1.0):
            raise ValueError(f"check tolerance must be a finite number >= 1, got {self.tolerance!r}")
        if not self.window_s > 0:
            raise ValueError("check window_s must be positive")

    def as_dict(self) -> dict:
        return {"tolerance": self.tolerance, "window_s": self.window_s}


@dataclass(frozen=True)
class CheckVerdict:
    """``kept`` (shape (n,), bool) over the generated rows; per check log the RMS kinematic residual (m/s) of
    the NW estimate on the base store, and on the base with each source's rows; the sources ``refused``."""

    kept: np.ndarray
    residual_base: dict[str, float]
    residual_with: dict[str, dict[str, float]]
    refused: list[str]

    def as_dict(self) -> dict:
        r = lambda d: {k: round(v, 6) for k, v in d.items()}
        return {"residual_base_mps": r(self.residual_base),
                "residual_with_source_mps": {s: r(d) for s, d in self.residual_with.items()},
                "refused_sources": self.refused}


class _Log:
    """One check log's measured channels (its ``vy`` column dropped before anything else)."""

    def __init__(self, test: LoggedTest) -> None:
        f = test.frame
        self.name = test.name
        self.vehicle = vehicle_constants(test.vehicle)
        self.frame = f.drop(columns="vy", errors="ignore")
        self.imu = tuple(self.frame[c].to_numpy(dtype=float) for c in ("ay", "yaw_rate", "vx"))

    def estimate(self, est: KernelEstimator) -> np.ndarray:
        return est.predict(self.frame, self.vehicle)["estimate"].to_numpy(dtype=float)

    def residual_rms(self, est: KernelEstimator, window_s: float) -> float:
        """The RMS kinematic residual (m/s) of ``est``'s vy estimate of this log."""
        return kinematic_residual_rms(self.estimate(est), *self.imu, window_s=window_s, dt_s=DT_S)


def _nw(store: ReferenceStore) -> KernelEstimator:
    return KernelEstimator("vy", "nw", "default", speed="log").fit(store)


def check_additions(base: ReferenceStore, added: pd.DataFrame, logs: Sequence[LoggedTest],
                    settings: CheckSettings = CheckSettings()) -> CheckVerdict:
    """Which of the generated rows ``added`` (store rows, all columns, a ``source`` column) keep the car's
    ``logs`` as consistent with their kinematics as the base store does, within ``settings.tolerance``: the rows
    of each source pass or fail together (module docstring)."""
    n = len(added)
    kept = np.ones(n, dtype=bool)
    if n == 0 or not logs:
        return CheckVerdict(kept, {}, {}, [])
    checks = [_Log(t) for t in logs]
    est = _nw(base)
    res_base = {c.name: c.residual_rms(est, settings.window_s) for c in checks}
    res_source: dict[str, dict[str, float]] = {}
    refused = []
    sources = added["source"].to_numpy()
    for src in sorted(set(sources)):
        mine = sources == src
        est = _nw(ReferenceStore.from_rows(pd.concat([base.table, added[mine]], ignore_index=True)))
        res_source[src] = {c.name: c.residual_rms(est, settings.window_s) for c in checks}
        if any(not res_source[src][name] <= settings.tolerance * res_base[name] for name in res_base):
            kept[mine] = False
            refused.append(src)
    return CheckVerdict(kept, res_base, res_source, refused)


__all__ = ["CheckSettings", "CheckVerdict", "check_additions"]
