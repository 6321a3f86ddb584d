"""Healing that does no harm: a base store's estimate, unless a healed store's agrees better with the car's own
kinematics.

Generated rows are believed as truth where they are selected, and they are wrong wherever the simulator's car is
not the test car. Measured on the demo's stores (``benchmarks/heal_arbiter.py``): putting the base store's
estimate back where the query lies in a part of the base store as dense as its own rows are moves a healed
store's RMSE by at most 0.005 m/s; the whole harm of a healed store (a lane change 0.067 -> 0.109 m/s) is where
the base store is thin, which is also where healing helps (a flick 0.79 -> 0.07). No density rule can tell the
two apart there; the car can. The vy an estimate gives must change as the accelerometer and yaw rate say:

    vy(t) - vy(t - W) = integral over (t - W, t] of (a_y - r v_x) dt     (kinematics, as in the fused filter)

up to the sensors' noise. For each candidate store c the residual e_c of that identity over the last
``window_s`` is squared and averaged over ``tau_s`` (m_c, an exponential mean); the output is the base store's
estimate unless some healed store has m_c < ``ratio`` m_base, then that of the lowest m_c. v_x is the mean of the
four wheel speeds (never the log's vx or vy): the rule reads no truth. A constant error (a steady offset)
leaves no residual, so it is not seen: the rule then keeps the base store, which is what "no harm" asks.

Each candidate runs its own stream (its previous-vy feature fed its own estimate, the honest recursive mode),
so every candidate's estimate is what it would be alone; only the choice is added.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pandas as pd

from .core import OUTPUT_COLUMNS, KernelEstimator, StepResult, stream_rows
from .features import DT_S, VehicleConstants
from .store import ReferenceStore

WHEELS = ("omega_fl", "omega_fr", "omega_rl", "omega_rr")
ARBITER_COLUMNS = (*OUTPUT_COLUMNS, "store", "kinematic_ms_base", "kinematic_ms_chosen")


ArbiterResult = NamedTuple("ArbiterResult", [*StepResult.__annotations__.items(), ("store", int),
                                              ("kinematic_ms_base", float), ("kinematic_ms_chosen", float)])
ArbiterResult.__doc__ = """One arbitrated estimate: the chosen store's :class:`~velheal.estimator.core.StepResult`
fields, the chosen store's index (0: the base store) and the running mean squares (m/s)^2 behind the choice."""


@dataclass(frozen=True)
class ArbiterSettings:
    """The choice rule (module docstring); defaults chosen on development logs, ``benchmarks/heal_arbiter.py``."""

    window_s: float = 1.0  # W: the kinematic residual's window
    tau_s: float = 2.0  # time constant of the residual's running mean square
    ratio: float = 0.5  # a healed store is used where its mean square is below ratio x the base store's

    def __post_init__(self) -> None:
        for name in ("window_s", "tau_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= DT_S):
                raise ValueError(f"ArbiterSettings.{name} must be a finite number >= {DT_S} s, got {value!r}")
        if not (isinstance(self.ratio, (int, float)) and 0.0 < self.ratio <= 1.0):
            raise ValueError(f"ArbiterSettings.ratio must be in (0, 1], got {self.ratio!r}")


class StoreArbiter:
    """Estimates of one target on a base store and healed stores, the base store's kept unless a healed store's
    is the more consistent with the kinematics (module docstring). scikit-learn's shape: settings here,
    :meth:`fit` the stores, :meth:`predict` a log or :meth:`stream` it sample by sample (the same numbers)."""

    def __init__(self, target: str = "vy", method: str = "nw", config: str = "default", *,
                 settings: ArbiterSettings = ArbiterSettings(), **overrides) -> None:
        if target != "vy":
            raise ValueError(f"StoreArbiter: the kinematic check is that of vy, got target {target!r}")
        self.target, self.method, self.config, self.settings = target, method, config, settings
        self.overrides = dict(overrides)  # to every store's KernelEstimator (e.g. speed="log" in the fused filter)

    def fit(self, base: ReferenceStore, healed: Sequence[ReferenceStore]) -> StoreArbiter:
        """One estimator per store: ``base`` first (index 0 of the output's ``store``), then ``healed``."""
        if not healed:
            raise ValueError("StoreArbiter.fit: give at least one healed store")
        self.estimators_ = [KernelEstimator(self.target, self.method, self.config, **self.overrides).fit(s)
                            for s in (base, *healed)]
        self.store_names_ = [s.name for s in (base, *healed)]
        return self

    def stream(self, vehicle: VehicleConstants) -> ArbiterStream:
        if not hasattr(self, "estimators_"):
            raise RuntimeError("StoreArbiter: call fit() first")
        return ArbiterStream(self, vehicle)

    def predict(self, df: pd.DataFrame, vehicle: VehicleConstants) -> pd.DataFrame:
        """Every row of a logged test: :data:`ARBITER_COLUMNS`; ``store`` is the index of the store whose estimate
        the row gives (0: the base store), ``kinematic_ms_*`` the running mean squares (m/s)^2 behind the choice.
        ``attrs['elapsed_s']``, ``attrs['failures']`` (invalid samples by reason, of the chosen estimates) and
        ``attrs['store_share']`` (share of rows per store name) describe the run."""
        stream = self.stream(vehicle)
        rows, elapsed = stream_rows(stream, df, [c for est in self.estimators_ for c in est.required_columns()])
        out = pd.DataFrame(rows, columns=list(ARBITER_COLUMNS))
        out = out.astype({"n_ellipsoid": np.int64, "n_used": np.int64, "valid": bool, "extrapolating": bool,
                          "store": np.int64})
        out.attrs["elapsed_s"] = elapsed
        out.attrs["failures"] = dict(stream.failures)
        counts = np.bincount(out["store"].to_numpy(), minlength=len(self.store_names_))
        out.attrs["store_share"] = {n: float(c) / max(len(out), 1) for n, c in zip(self.store_names_, counts)}
        return out


def kinematic_rate(frame: pd.DataFrame, wheel_radius_m: float) -> np.ndarray:
    """a_y - r v_x (m/s^2, shape (n,)) of a logged test's rows, v_x from the mean of the four wheel speeds."""
    vx = wheel_radius_m * frame[list(WHEELS)].to_numpy(dtype=float).mean(axis=1)
    return frame["ay"].to_numpy(dtype=float) - frame["yaw_rate"].to_numpy(dtype=float) * vx


def arbitrate(estimates: np.ndarray, valid: np.ndarray, rate: np.ndarray,
              settings: ArbiterSettings = ArbiterSettings()) -> tuple[np.ndarray, np.ndarray]:
    """The choice of :class:`ArbiterStream` over whole candidate estimates already made: ``estimates`` and
    ``valid`` of shape (n, c) (column 0 the base store), ``rate`` (n,) from :func:`kinematic_rate`. Returns the
    chosen column per row (n,) and the running mean squares (n, c). For choosing settings on many candidate
    estimates at once (each candidate's estimate does not depend on the choice)."""
    n, c = estimates.shape
    k = max(1, round(settings.window_s / DT_S))
    alpha = min(DT_S / settings.tau_s, 1.0)
    v = np.where(valid, estimates, np.nan)
    inc = np.concatenate(([0.0], np.cumsum(np.where(np.isfinite(rate), rate, 0.0) * DT_S)))
    bad = np.concatenate(([0], np.cumsum(~np.isfinite(rate))))
    e = np.full((n, c), np.nan)
    if n > k:
        change = inc[k + 1:] - inc[1:n - k + 1]
        change[(bad[k + 1:] - bad[1:n - k + 1]) > 0] = np.nan
        e[k:] = v[k:] - v[:-k] - change[:, None]
    ms = np.zeros((n, c))
    m = np.zeros(c)
    for i in range(n):
        ok = np.isfinite(e[i])
        m[ok] += alpha * (e[i, ok] ** 2 - m[ok])
        ms[i] = m
    chosen = np.zeros(n, dtype=np.int64)
    for i in range(n):
        best = settings.ratio * ms[i, 0]
        for j in range(1, c):
            if valid[i, j] and ms[i, j] < best:
                chosen[i], best = j, ms[i, j]
    return chosen, ms


class ArbiterStream:
    """One vehicle's estimates, a 40 Hz sample at a time: each candidate's own stream, the kinematic residual of
    each over the last window, and the choice."""

    def __init__(self, arbiter: StoreArbiter, vehicle: VehicleConstants) -> None:
        s = arbiter.settings
        self.streams = [est.stream(vehicle) for est in arbiter.estimators_]
        self.k = max(1, round(s.window_s / DT_S))
        self.alpha = min(DT_S / s.tau_s, 1.0)
        self.ratio = s.ratio
        self.radius_m = vehicle.wheel_radius_m
        self.estimators = arbiter.estimators_
        self.chosen = 0  # the store of the last estimate
        n = len(self.streams)
        self.ms = [0.0] * n  # running mean square of each candidate's residual, (m/s)^2
        self.history = [deque(maxlen=self.k + 1) for _ in range(n)]  # each candidate's last vy (NaN: invalid)
        self.total = 0.0  # running integral of a_y - r v_x (m/s), non-finite samples counted as 0
        self.totals = deque([0.0], maxlen=self.k + 1)  # its values after the window's samples and the one before
        self.gaps = deque(maxlen=self.k)  # whether each of the window's samples had no finite rate
        self.failures: Counter[str] = Counter()

    @property
    def chosen_estimator(self) -> KernelEstimator:
        """The estimator of the store the last estimate came from."""
        return self.estimators[self.chosen]

    @property
    def last_features(self) -> np.ndarray | None:
        """The features of the last sample, in the chosen store's estimator (its stream's)."""
        return self.streams[self.chosen].last_features

    def set_previous(self, value: float) -> None:
        """The previous-vy value fed to every store's next step (the fused filter feeds its own estimate)."""
        for st in self.streams:
            st.set_previous(value)

    def step(self, sample: Mapping[str, float]) -> ArbiterResult:
        """One row of :data:`ARBITER_COLUMNS` for ``sample`` (the channels a kernel stream takes)."""
        results: list[StepResult] = [st.step(sample) for st in self.streams]
        rate = self._rate(sample)
        finite = math.isfinite(rate)
        self.total += rate * DT_S if finite else 0.0  # the additions of arbitrate's cumulative sum, in its order
        self.totals.append(self.total)
        self.gaps.append(not finite)
        change = self.totals[-1] - self.totals[0] if not any(self.gaps) else math.nan
        for c, res in enumerate(results):
            h = self.history[c]
            h.append(res.estimate if res.valid else math.nan)
            if len(h) == self.k + 1:
                e = h[-1] - h[0] - change
                if math.isfinite(e):
                    self.ms[c] += self.alpha * (e * e - self.ms[c])
        chosen = 0
        best = self.ratio * self.ms[0]
        for c in range(1, len(results)):
            if results[c].valid and self.ms[c] < best:
                chosen, best = c, self.ms[c]
        res = results[chosen]
        if not res.valid:
            self.failures[res.reason] += 1
        self.chosen = chosen
        return ArbiterResult(*res, chosen, self.ms[0], self.ms[chosen])

    def _rate(self, sample: Mapping[str, float]) -> float:
        """a_y - r v_x (m/s^2), v_x from the mean wheel speed; NaN when a channel is missing or not a number."""
        try:
            vx = self.radius_m * sum(float(sample[w]) for w in WHEELS) / 4.0
            return float(sample["ay"]) - float(sample["yaw_rate"]) * vx
        except (KeyError, TypeError, ValueError):  # every candidate's stream refuses that sample too, and counts it
            return math.nan


__all__ = ["ARBITER_COLUMNS", "ArbiterResult", "ArbiterSettings", "ArbiterStream", "StoreArbiter", "arbitrate", "kinematic_rate"]
