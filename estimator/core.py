"""The kernel velocity estimator: scikit-learn shaped, with a 40 Hz streaming twin that reproduces it exactly.

``KernelEstimator(target, method, config, **overrides)`` freezes its settings; ``fit(store)`` prepares the
selector; ``predict(df, vehicle)`` runs a fresh :class:`EstimatorStream` over the rows, so batch and
streaming results are the same floating-point numbers.

Recursion guards; the reported estimate itself is never altered, only the previous-v_y value fed back as a
feature. ``clip_rate``: the estimate clipped to the store's target range and rate-limited to
``guard_rate_mps2 * dt`` per step (|v_dot| of a car stays far below 15 m/s^2 outside a crash).
``nw_feedback`` (default): as ``clip_rate``, and for GPR the value fed back is the Nadaraya–Watson mean of the
same neighbours instead of the GPR mean. A GP mean can leave the range of its neighbours' targets, and fed
back it walks further out (demo: a low-speed harsh-steer test drifted to 0.26 m/s RMSE, 1.4 m/s on a smaller
store); the NW mean is a convex combination of reference targets and cannot run away. For NW both guards
are the same.

Kinematic feedback (``kinematic_feedback`` = beta; 0, off, in both configs until it is measured everywhere the
estimator is): the previous v_y fed back is a complementary filter of the guarded estimate and the IMU's
kinematics, fed_k = beta (fed_{k-1} + dt (a_y - r u)) + (1 - beta) guarded_k. An estimate that lags a fast swing
(the first steer of a harsh test: no reference point has the true previous v_y beside that lagging one) is fed
back with the lag partly taken up by the measured a_y - r u, instead of selecting neighbours that lag as much
again. Measured in ``benchmarks/results/kinematic_feedback.md`` (development logs; beta 0.5: NW and GPR vy RMSE
0.877x in geometric mean over 30 log x store x method cases, the worst 1.49x).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd

from .features import DEFAULT_SETS, DT_S, THESIS_SETS, FeatureStream, VehicleConstants, get_feature_set
from .gpr import Z95, GPRSettings, fit_global_hyperparameters, gpr_tree_step, interval_inflation
from .nw import NWSettings, nw_tree_step
from .selection import EllipsoidSelector, SelectionSettings, StreamSelector, auto_r0, radii
from .store import ReferenceStore, StoreError

METHODS = ("nw", "gpr")
CONFIGS = ("default", "thesis")
SPEED_SOURCES = ("estimate", "log")
PREV_MODES = ("recursive", "teacher")
GUARDS = ("nw_feedback", "clip_rate", "none")
OUTPUT_COLUMNS = ("t", "estimate", "lower", "upper", "n_ellipsoid", "n_used", "valid", "extrapolating", "reason")
REASON_INPUT_MISSING = "input: a channel is missing or not a number"
REASON_INPUT_NON_FINITE = "input: a channel is not finite"
REASON_CHOLESKY = "gpr: Cholesky factorisation failed, estimate is the neighbours' mean"
SAMPLE_COLUMNS = ("swa", "omega_fl", "omega_fr", "omega_rl", "omega_rr", "ax", "ay", "yaw_rate")
_AY, _YAW_RATE = SAMPLE_COLUMNS.index("ay"), SAMPLE_COLUMNS.index("yaw_rate")


@dataclass(frozen=True)
class EstimatorSettings:
    """``feature_set``: registry name; ``speed``: u for the lateral features from a longitudinal NW estimator
    fitted on the same store (``estimate``) or from the log's ``vx`` (``log``); ``prev_mode``: ``recursive`` (own
    previous output, the honest default) or ``teacher`` (true previous target, analysis only); ``initial_prev``
    the previous-target value before the first sample (m/s)."""

    feature_set: str
    speed: str = "estimate"
    prev_mode: str = "recursive"
    guard: str = "nw_feedback"
    guard_rate_mps2: float = 15.0
    initial_prev: float = 0.0
    kinematic_feedback: float = 0.0

    def __post_init__(self) -> None:
        get_feature_set(self.feature_set)
        for name, value, allowed in (("speed", self.speed, SPEED_SOURCES), ("prev_mode", self.prev_mode, PREV_MODES),
                                     ("guard", self.guard, GUARDS)):
            if value not in allowed:
                raise ValueError(f"EstimatorSettings: {name} must be one of {allowed}, got {value!r}")
        if not self.guard_rate_mps2 > 0:
            raise ValueError("EstimatorSettings: guard_rate_mps2 must be positive")
        if not 0.0 <= self.kinematic_feedback < 1.0:
            raise ValueError(f"EstimatorSettings: kinematic_feedback must be in [0, 1), got {self.kinematic_feedback!r}")


def preset(target: str, method: str, config: str) -> tuple[EstimatorSettings, SelectionSettings, NWSettings,
                                                              GPRSettings]:
    """Settings of a named configuration. ``thesis``: chapter 3/4 as published; ``default``: the improved one."""
    if config == "thesis":
        return (EstimatorSettings(THESIS_SETS[target], guard="none"),
                SelectionSettings(r0=0.015, radius_rule="inverse_square", importance="pearson"),
                NWSettings(), GPRSettings(hyperparameters="per_estimate", interval="gp"))
    if config == "default":
        return (EstimatorSettings(DEFAULT_SETS[target]),
                SelectionSettings(r0="auto", radius_rule="inverse_square", importance="pearson_abs"),
                NWSettings(), GPRSettings(hyperparameters="per_estimate", interval="honest"))
    raise ValueError(f"unknown config {config!r}; known: {', '.join(CONFIGS)}")


SETTING_GROUPS = (EstimatorSettings, SelectionSettings, NWSettings, GPRSettings)
SETTING_NAMES = tuple(f.name for group in SETTING_GROUPS for f in fields(group))


class StepResult(NamedTuple):
    """One estimate. ``lower``/``upper`` bound the 95 % interval (GPR; NaN for NW); ``valid`` False with the
    ``reason`` when the sample could not be estimated (the last valid estimate is held) or the estimate is a
    fallback; ``reason`` is empty for a valid estimate. A named tuple: immutable, and built in a third of a
    frozen dataclass's time (0.7 vs 2.5 µs, once per 40 Hz step)."""

    t: float
    estimate: float
    lower: float
    upper: float
    n_ellipsoid: int
    n_used: int
    valid: bool
    extrapolating: bool
    reason: str = ""


class KernelEstimator:
    """Local kernel estimator of ``vx`` or ``vy`` (``method`` ``nw`` or ``gpr``, ``config`` ``default``/``thesis``).

    Keyword overrides name a field of :class:`EstimatorSettings`, :class:`SelectionSettings`,
    :class:`NWSettings` or :class:`GPRSettings` (every field has a name of its own, :data:`SETTING_NAMES`),
    e.g. ``KernelEstimator('vy', 'nw', r0=0.02, speed='log')``. :meth:`get_params` gives them all back:
    ``KernelEstimator(**est.get_params())`` is the same estimator; :func:`write_settings` and
    :func:`read_settings` keep them in a TOML file.
    """

    def __init__(self, target: str = "vy", method: str = "nw", config: str = "default", **overrides) -> None:
        if target not in ("vx", "vy"):
            raise ValueError(f"KernelEstimator: target must be 'vx' or 'vy', got {target!r}")
        if method not in METHODS:
            raise ValueError(f"KernelEstimator: method must be one of {METHODS}, got {method!r}")
        self.target, self.method, self.config = target, method, config
        groups = list(preset(target, method, config))
        unknown = dict(overrides)
        for gi, group in enumerate(groups):
            names = {f.name for f in fields(group)}
            mine = {k: unknown.pop(k) for k in list(unknown) if k in names}
            if mine:
                groups[gi] = replace(group, **mine)
        if unknown:
            raise ValueError(f"KernelEstimator: unknown setting(s) {', '.join(sorted(unknown))}")
        self.settings, self.selection, self.nw, self.gpr = groups
        fs = get_feature_set(self.settings.feature_set)
        if fs.target != target:
            raise ValueError(f"KernelEstimator: feature set {fs.name!r} is for {fs.target}, not {target}")
        self.feature_set = fs
        self._fitted = False

    def get_params(self) -> dict:
        """Target, method, config and every setting by its name (plain values, as the constructor takes them)."""
        out = {"target": self.target, "method": self.method, "config": self.config}
        for group in (self.settings, self.selection, self.nw, self.gpr):
            out.update(asdict(group))
        return out

    def __repr__(self) -> str:
        return f"KernelEstimator(target={self.target!r}, method={self.method!r}, config={self.config!r})"

    # --- fitting ------------------------------------------------------------------------------------------

    def min_store_rows(self) -> int:
        """Fewest store rows that fill one neighbourhood: the auto radius's count, GPR's neighbours (+1)."""
        need = (self.selection.auto_count if self.selection.r0 == "auto" else 1) + 1
        return max(need, self.gpr.n_neighbours + 1) if self.method == "gpr" else need

    def fit(self, store: ReferenceStore) -> KernelEstimator:
        """Prepare normalisation, importances, radii and the k-d tree from a reference store."""
        if self.settings.kinematic_feedback and self.target == "vy" and not self.feature_set.uses_u:
            raise ValueError(f"KernelEstimator: kinematic_feedback needs the speed u, which feature set "
                             f"{self.feature_set.name!r} does not use (set kinematic_feedback=0)")
        need = self.min_store_rows()
        if len(store) < need:
            raise StoreError(store.name, f"holds {len(store)} rows; {self.method} on {self.target} needs at least "
                                         f"{need} (one neighbourhood of reference points)")
        fs = store.feature_set(self.feature_set)
        X = store.X(fs)
        self.y_ = np.ascontiguousarray(store.y(self.target))
        self.lo_, self.hi_ = store.bounds(fs)
        self.importances_ = store.importances(fs, self.selection.importance)
        sel = self.selection
        shape = radii(self.importances_, 1.0, sel.radius_rule)
        self.r0_ = (auto_r0(X, self.lo_, self.hi_, shape, sel.auto_count, sel.auto_probes, sel.auto_seed)
                    if sel.r0 == "auto" else float(sel.r0))
        self.radii_ = self.r0_ * shape
        self.selector_ = EllipsoidSelector(X, self.lo_, self.hi_, self.radii_)
        self.groups_ = store.codes("vehicle")
        self.y_range_ = (float(self.y_.min()), float(self.y_.max()))
        self.y_cap_var_ = (0.5 * (self.y_range_[1] - self.y_range_[0])) ** 2
        self.store_name_ = store.name
        self.theta_ = np.zeros(3)
        self.density_ref_ = 1.0
        if self.method == "gpr":
            self._fit_gpr_reference()
        self.speed_estimator_ = None
        if self.target == "vy" and self.feature_set.uses_u and self.settings.speed == "estimate":
            self.speed_estimator_ = KernelEstimator("vx", "nw", self.config).fit(store)
        self._fitted = True
        return self

    def _fit_gpr_reference(self) -> None:
        rng = np.random.default_rng(self.gpr.fast_fit_seed)
        n = self.selector_.n
        k = min(self.gpr.n_neighbours, n - 1)
        probe = rng.choice(n, size=min(self.gpr.fast_fit_points, n), replace=False)
        d, idx = self.selector_.tree.query(self.selector_.Z[probe], k + 1)
        d, idx = d[:, 1:], idx[:, 1:]
        self.density_ref_ = max(float(np.median(d.mean(axis=1))), 1e-12)
        if self.gpr.hyperparameters == "fast":
            Zs = self.selector_.Z[idx] - self.selector_.Z[probe][:, None, :]
            ys = self.y_[idx]
            self.theta_ = fit_global_hyperparameters(np.ascontiguousarray(Zs), np.ascontiguousarray(ys))

    def _check_fitted(self) -> None:
        if not self._fitted:
            raise RuntimeError(f"{self!r} is not fitted: call fit(store) first")

    # --- estimation ---------------------------------------------------------------------------------------

    def stream(self, vehicle: VehicleConstants) -> EstimatorStream:
        """A streaming estimator for one vehicle, fed one 40 Hz sample at a time."""
        self._check_fitted()
        return EstimatorStream(self, vehicle)

    def predict(self, df: pd.DataFrame, vehicle: VehicleConstants, *,
                features: dict[int, np.ndarray] | None = None) -> pd.DataFrame:
        """Estimate every row of a logged test: DataFrame with :data:`OUTPUT_COLUMNS` (one row per sample).

        ``frame.attrs['elapsed_s']`` holds the total estimation time, ``frame.attrs['failures']`` the count of
        invalid samples by reason (:attr:`EstimatorStream.failures`). ``features``: a dict that receives the
        query's feature vector (shape (d,)) of every sample that got one, by its row number (so that a figure of
        one estimate need not step the estimator again).
        """
        self._check_fitted()
        stream = self.stream(vehicle)
        stream.feature_log = features
        rows, elapsed = stream_rows(stream, df, self.required_columns())
        out = pd.DataFrame(rows, columns=list(OUTPUT_COLUMNS))
        out = out.astype({"n_ellipsoid": np.int64, "n_used": np.int64, "valid": bool, "extrapolating": bool})
        out.attrs["elapsed_s"] = elapsed
        out.attrs["failures"] = dict(stream.failures)
        return out


    def required_columns(self) -> list[str]:
        """The columns of a logged test that :meth:`predict` and a stream read."""
        need = ["t", *SAMPLE_COLUMNS]
        if self.feature_set.uses_u and self.settings.speed == "log":
            need.append("vx")
        if self.settings.prev_mode == "teacher" and self.feature_set.uses_prev:
            need.append(self.target)
        return need

    def estimate_features(self, X: np.ndarray) -> pd.DataFrame:
        """Estimates for ready feature rows X (shape (n, d), store column order), e.g. teacher-forced store rows."""
        self._check_fitted()
        stream = EstimatorStream(self, None)
        rows = [stream._estimate(np.asarray(x, dtype=float), math.nan) for x in np.asarray(X, dtype=float)]
        return pd.DataFrame(rows, columns=list(OUTPUT_COLUMNS))


def stream_rows(stream, df: pd.DataFrame, need: Sequence[str]) -> tuple[list, float]:
    """Step ``stream`` through every row of ``df`` (its columns ``need``, refused by name when missing): the
    stream's results and the seconds the steps took (the batch path of every streaming estimator)."""
    cols = list(dict.fromkeys(need))
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise ValueError(f"predict: missing column(s) {', '.join(missing)}")
    arrays = [df[c].to_numpy(dtype=float).tolist() for c in cols]
    started = time.perf_counter()
    rows = [stream.step(dict(zip(cols, values))) for values in zip(*arrays)]
    return rows, time.perf_counter() - started


class EstimatorStream:
    """Streaming twin of :meth:`KernelEstimator.predict`; keeps its own feature history and previous output.

    Selection goes through a :class:`~estimator.selection.StreamSelector` (``selector``; exact, warm-started
    along a trajectory); NW and GPR each run the whole estimate in one numba call (:func:`~estimator.nw.nw_tree_step`,
    :func:`~estimator.gpr.gpr_tree_step`). ``step`` never raises: a sample with a missing or non-finite channel gives ``valid=False``, holds the last
    valid estimate (NaN before the first) and is not entered into the history; the next good sample recovers.
    """

    def __init__(self, est: KernelEstimator, vehicle: VehicleConstants) -> None:
        self.est = est
        self.vehicle = vehicle
        self.features = FeatureStream(vehicle, est.feature_set) if vehicle is not None else None
        self._speed = est.speed_estimator_.stream(vehicle) if est.speed_estimator_ is not None else None
        self._uses_u = est.feature_set.uses_u
        self._teacher = est.settings.prev_mode == "teacher" and est.feature_set.uses_prev
        self._needs_vx = self._uses_u and est.settings.speed == "log"
        self._lo, self._hi = est.lo_, est.hi_
        self.selector = StreamSelector(est.selector_)
        self._nw_fast = None  # the arguments of the one-call NW step (nw_tree_step) around the query's guess
        if est.method == "nw":
            tree = est.selector_.rotated()
            self._nw_fast = ((np.ascontiguousarray(self._lo, dtype=float), np.ascontiguousarray(self._hi, dtype=float),
                              est.selector_.lo, est.selector_.scale, tree.arrays, est.y_, int(est.selection.k_min),
                              int(est.selection.k_max)),
                             (est.nw.bandwidth_rule == "median", float(est.nw.bandwidth_factor)))
        self._k = int(est.selection.k_min if est.method == "nw" else est.gpr.n_neighbours)  # for the next guess
        self._count_above = int(est.selection.k_max) if est.selection.exact_count else None
        self._y_lo, self._y_hi = est.y_range_
        self._guard = est.settings.guard != "none"
        self._nw_feedback = est.settings.guard == "nw_feedback" and est.method == "gpr"
        self._gpr_fast = None  # the arguments of the one-call GPR step (gpr_tree_step) around the query's guess
        if est.method == "gpr":
            g = est.gpr
            self._gpr_fast = ((np.ascontiguousarray(self._lo, dtype=float), np.ascontiguousarray(self._hi, dtype=float),
                               est.selector_.lo, est.selector_.scale, est.selector_.rotated().arrays, est.selector_.Z,
                               est.y_, est.groups_, int(g.n_neighbours), int(est.selection.k_max)),
                              (est.theta_, g.hyperparameters == "per_estimate", int(g.max_iter), self._nw_feedback,
                               est.nw.bandwidth_rule == "median", float(est.nw.bandwidth_factor),
                               g.interval == "honest", float(est.density_ref_), float(g.density_gain),
                               float(est.y_cap_var_)))
        self._feedback = math.nan
        self._max_delta = est.settings.guard_rate_mps2 * DT_S
        self._fed = float(est.settings.initial_prev)
        self._beta = float(est.settings.kinematic_feedback) if est.target == "vy" else 0.0
        self._last_true: float | None = None
        self._last = StepResult(math.nan, math.nan, math.nan, math.nan, 0, 0, False, False)
        self.last_features: np.ndarray | None = None
        self.feature_log: dict[int, np.ndarray] | None = None  # row number -> features, when a caller asks
        self._row = -1
        self.failures: Counter[str] = Counter()

    def step(self, sample: Mapping[str, float]) -> StepResult:
        self._row += 1
        t = math.nan
        try:
            t = float(sample.get("t", math.nan))
            raw = [float(sample[c]) for c in SAMPLE_COLUMNS]
            vx = float(sample["vx"]) if self._needs_vx else 0.0
            truth = float(sample[self.est.target]) if self._teacher else 0.0
        except (KeyError, TypeError, ValueError, AttributeError):
            return self._invalid(t, REASON_INPUT_MISSING)
        if not (all(map(math.isfinite, raw)) and math.isfinite(vx) and math.isfinite(truth)):
            return self._invalid(t, REASON_INPUT_NON_FINITE)
        try:
            result = self._step(t, raw, vx, truth)
        except Exception as exc:  # a numerical failure must not stop a 40 Hz loop: counted and flagged
            return self._invalid(t, f"{type(exc).__name__}: {exc}")
        if not result.valid:
            self.failures[result.reason] += 1
        return result

    def _invalid(self, t: float, reason: str) -> StepResult:
        """The held last valid estimate, flagged invalid with ``reason`` (counted in :attr:`failures`)."""
        self.failures[reason] += 1
        held = self._last
        return StepResult(t, held.estimate, held.lower, held.upper, 0, 0, False, False, reason)

    def _step(self, t: float, raw: list, vx: float, truth: float) -> StepResult:
        if self._uses_u:
            speed = self._speed
            if speed is not None:
                if speed._needs_vx or speed._teacher:
                    sub = speed.step({"t": t, **dict(zip(SAMPLE_COLUMNS, raw))})
                else:  # what speed.step does with a sample already checked, failures raising here
                    sub = speed._step(t, raw, 0.0, 0.0)
                if not sub.valid:
                    raise FloatingPointError(f"speed estimate invalid ({sub.reason})")
                u = sub.estimate
            else:
                u = vx
        else:
            u = 0.0
        if self._teacher:
            prev = truth if self._last_true is None else self._last_true
        else:
            prev = self._fed
        x = self.features.push(*raw, u, prev)
        self.last_features = x
        if self.feature_log is not None:
            self.feature_log[self._row] = x
        result = self._estimate(x, t)
        before = self._fed
        self._feed(result.estimate)
        if self._beta:  # fed_k = beta (fed_{k-1} + dt (a_y - r u)) + (1 - beta) guarded_k
            kinematic = before + DT_S * (raw[_AY] - raw[_YAW_RATE] * u)
            self._fed = self._beta * kinematic + (1.0 - self._beta) * self._fed
        self._last_true = truth
        if result.valid:
            self._last = result
        return result

    def _estimate(self, x: np.ndarray, t: float) -> StepResult:
        fast = self._nw_fast
        stream = self.selector
        if fast is not None:  # NW: selection, bandwidth and kernel mean in one numba call
            head, tail = fast
            value, n_ell, n_used, extrapolating, dcap2, finite = nw_tree_step(x, *head, stream.next_guess(), *tail)
            stream.queries += 1
            if not finite:
                raise ValueError("selection: the query point must be finite")
            stream.record(n_ell, dcap2, self._k)
            if self._count_above is not None and n_ell > self._count_above:
                n_ell = self.est.selector_.count(self.est.selector_.scaled(x))
            if not math.isfinite(value):
                raise FloatingPointError("non-finite estimate")
            return StepResult(t, value, math.nan, math.nan, n_ell, n_used, True, extrapolating)
        head, tail = self._gpr_fast  # GPR: selection, fit, NW feedback and interval in one numba call
        value, var, feedback, n_ell, n_used, dcap2, extrapolating, finite, factored = gpr_tree_step(
            x, *head, stream.next_guess(), *tail)
        stream.queries += 1
        if not finite:
            raise ValueError("selection: the query point must be finite")
        stream.record(n_ell, dcap2, self._k)
        if self._count_above is not None and n_ell > self._count_above:
            n_ell = self.est.selector_.count(self.est.selector_.scaled(x))
        self._feedback = feedback
        half = Z95 * math.sqrt(var)
        if not math.isfinite(value):
            raise FloatingPointError("non-finite estimate")
        return StepResult(t, value, value - half, value + half, n_ell, n_used, factored, extrapolating,
                          "" if factored else REASON_CHOLESKY)

    def set_previous(self, value: float) -> None:
        """Replace the previous-target value fed to the next step (the fused filter feeds its own estimate)."""
        self._fed = float(value)

    def _feed(self, value: float) -> None:
        if not self._guard:
            self._fed = value
            return
        if self._nw_feedback:
            value = self._feedback
        # min(max(value, lo), hi), then the same with the rate limits: Python's min and max written out
        lo, hi = self._y_lo, self._y_hi
        v = lo if lo > value else value
        v = hi if hi < v else v
        lo, hi = self._fed - self._max_delta, self._fed + self._max_delta
        v = lo if lo > v else v
        self._fed = hi if hi < v else v


def write_settings(estimator: KernelEstimator, path: str | Path) -> Path:
    """Write :meth:`KernelEstimator.get_params` to a TOML file (one key per setting; atomically)."""
    import tomli_w

    from velheal.atomic import write_bytes

    path = Path(path)
    write_bytes(path, tomli_w.dumps(estimator.get_params()).encode("utf-8"))
    return path


def read_settings(path: str | Path) -> KernelEstimator:
    """The (unfitted) estimator of a settings file written by :func:`write_settings`; an unknown key or a bad
    value raises ValueError naming the file and the key."""
    import tomllib

    path = Path(path)
    try:
        params = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: not a readable settings file ({exc})") from exc
    unknown = sorted(set(params) - {"target", "method", "config", *SETTING_NAMES})
    if unknown:
        raise ValueError(f"{path}: unknown setting(s) {', '.join(unknown)}")
    try:
        return KernelEstimator(**params)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from exc


def _interval_inflation(est: KernelEstimator, d: np.ndarray, idx: np.ndarray, var: float) -> float:
    """Extra variance (m/s)^2 for a sparse neighbourhood and for neighbours from vehicles that disagree
    (:func:`~estimator.gpr.interval_inflation` for the neighbours of store rows idx at distances d).

    The total standard deviation is capped at half the store's target range (with no neighbour near, all that is
    known is that v_y lies in the range the reference covers), unless the GP's own is larger: on noisy foreign
    logs the neighbours lie 40-700 typical distances away and the uncapped interval reached +-200 m/s. (A cap at
    the store's target standard deviation, 0.12 m/s on the base store, cut the coverage on the demo's harsh
    tests from 0.12-0.69 to 0.05-0.43.)"""
    return interval_inflation(np.ascontiguousarray(d, dtype=float), est.y_[idx], est.groups_[idx], float(var),
                              float(est.density_ref_), float(est.gpr.density_gain), float(est.y_cap_var_))


__all__ = [
    "CONFIGS",
    "METHODS",
    "OUTPUT_COLUMNS",
    "REASON_CHOLESKY",
    "SETTING_NAMES",
    "EstimatorSettings",
    "EstimatorStream",
    "KernelEstimator",
    "StepResult",
    "preset",
    "read_settings",
    "write_settings",
]
