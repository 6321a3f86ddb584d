"""Vehicle-normalised features for the kernel velocity estimators (thesis chapter 4).

A feature is a *quantity* (a function of one 40 Hz sample, the vehicle constants, the speed ``u`` and the
previous target) optionally taken ``lag`` samples back (column ``<quantity>_lag<N>``). The same quantity
functions run on numpy columns (:func:`compute_features`, reference data) and on Python floats (the
streaming estimator), so both paths perform identical IEEE operations.

History rule for the first rows of a log: values before the first sample are taken equal to the first
sample (the log is assumed to start in a steady state), so every row is valid. The previous-target
feature at row 0 is ``prev_target[0]`` when given, otherwise the true value at row 0 (reference data).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields
from operator import itemgetter

import numpy as np
import pandas as pd

G_MPS2 = 9.80665
DT_S = 0.025
KPH = 1.0 / 3.6

RAW_COLUMNS = ("swa", "omega_fl", "omega_fr", "omega_rl", "omega_rr", "ax", "ay", "yaw_rate")
CORNERS = ("fl", "fr", "rl", "rr")


@dataclass(frozen=True)
class VehicleConstants:
    """The eight numbers of a vehicle sidecar (SI units)."""

    mass_kg: float
    yaw_inertia_kgm2: float
    wheel_radius_m: float
    cg_to_front_m: float
    cg_to_rear_m: float
    track_m: float
    steering_ratio: float
    name: str = ""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "name":
                continue
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"vehicle {self.name!r}: {f.name} must be a positive finite number, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        if self.steering_ratio <= 1.0:
            raise ValueError(f"vehicle {self.name!r}: steering_ratio must be > 1, got {self.steering_ratio}")

    @classmethod
    def from_mapping(cls, m: Mapping[str, object]) -> VehicleConstants:
        """Build from a parsed sidecar; keys other than the eight constants are ignored."""
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n != "name" and n not in m]
        if missing:
            raise ValueError(f"vehicle {m.get('name', '')!r}: missing field(s) {', '.join(missing)}")
        return cls(**{n: m[n] for n in names if n in m})


@dataclass(frozen=True)
class FeatureSet:
    """A named list of feature columns for one target and the parameters of their quantities.

    ``wheel_clip``: ``None`` (no clip), ``("absolute", v_max_mps)`` or ``("relative", ratio, offset_mps)``
    meaning each wheel speed is clipped to ``ratio * min(four wheel speeds) + offset`` (a free-spinning
    wheel, whatever the vehicle's top speed). ``rdot``: ``("difference", n_steps)`` backward difference
    over ``n_steps`` samples, or ``("gasser_muller", bandwidth_s, window_steps)`` the causal kernel
    derivative of :mod:`estimator.derivatives`. ``u_min_mps`` bounds the speed in divisions by ``u``.
    """

    name: str
    target: str
    features: tuple[str, ...]
    wheel_clip: tuple | None = None
    rdot: tuple = ("difference", 3)
    u_min_mps: float = 1.0
    description: str = ""

    def __post_init__(self) -> None:
        if self.target not in ("vx", "vy"):
            raise ValueError(f"feature set {self.name!r}: target must be 'vx' or 'vy', got {self.target!r}")
        object.__setattr__(self, "features", tuple(self.features))
        object.__setattr__(self, "wheel_clip", None if self.wheel_clip is None else tuple(self.wheel_clip))
        object.__setattr__(self, "rdot", tuple(self.rdot))
        if not self.features or len(set(self.features)) != len(self.features):
            raise ValueError(f"feature set {self.name!r}: features must be non-empty and distinct")
        for feat in self.features:
            quantity, _lag = split_lag(feat)
            if quantity not in QUANTITIES:
                raise ValueError(f"feature set {self.name!r}: unknown quantity {quantity!r} in {feat!r}")
        if self.wheel_clip is not None and self.wheel_clip[0] not in ("absolute", "relative"):
            raise ValueError(f"feature set {self.name!r}: wheel_clip kind must be absolute|relative")
        if self.rdot[0] not in ("difference", "gasser_muller"):
            raise ValueError(f"feature set {self.name!r}: rdot method must be difference|gasser_muller")

    @property
    def columns(self) -> tuple[str, ...]:
        """Store column names: wheel speeds carry their clip rule so sets with other clips can share a store."""
        return tuple(self.column(f) for f in self.features)

    def column(self, feature: str) -> str:
        quantity, lag = split_lag(feature)
        if quantity.startswith("ws_") and self.wheel_clip is not None:
            if self.wheel_clip[0] == "absolute":
                quantity = f"{quantity}_max{self.wheel_clip[1] / KPH:g}kph"
            else:
                quantity = f"{quantity}_rel{self.wheel_clip[1]:g}+{self.wheel_clip[2]:g}"
        return quantity if lag == 0 else f"{quantity}_lag{lag}"

    @property
    def max_lag(self) -> int:
        return max(split_lag(f)[1] for f in self.features)

    @property
    def uses_prev(self) -> bool:
        return any(split_lag(f)[0] == "prev" for f in self.features)

    @property
    def uses_u(self) -> bool:
        return any(QUANTITIES[split_lag(f)[0]].needs_u for f in self.features)

    def shared_params(self) -> tuple:
        """Parameters that change the meaning of an unsuffixed column: sets in one store must agree."""
        return (self.rdot, self.u_min_mps)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> FeatureSet:
        wheel_clip = d.get("wheel_clip")
        return cls(
            name=d["name"], target=d["target"], features=tuple(d["features"]),
            wheel_clip=None if wheel_clip is None else tuple(wheel_clip), rdot=tuple(d.get("rdot", ("difference", 3))),
            u_min_mps=float(d.get("u_min_mps", 1.0)), description=d.get("description", ""),
        )


def split_lag(feature: str) -> tuple[str, int]:
    """``'ay_g_lag4' -> ('ay_g', 4)``; ``'ay_g' -> ('ay_g', 0)``."""
    base, sep, lag = feature.rpartition("_lag")
    if sep and lag.isdigit():
        return base, int(lag)
    return feature, 0


# ----------------------------------------------------------------------------------------------------
# Quantities. ``s`` holds the sample's channels (swa, omega_*, ax, ay, r, u, rdot, prev) as floats or
# arrays of equal length; ``v`` the vehicle; ``fs`` the feature set.


def _minimum(a, b):
    return min(a, b) if isinstance(a, float) and isinstance(b, float) else np.minimum(a, b)


def _maximum(a, b):
    return max(a, b) if isinstance(a, float) and isinstance(b, float) else np.maximum(a, b)


@dataclass(frozen=True)
class Quantity:
    fn: Callable
    unit: str
    needs_u: bool = False


def _wheel_speed(corner: str) -> Callable:
    def fn(s, v: VehicleConstants, fs: FeatureSet):
        w = v.wheel_radius_m * s[f"omega_{corner}"]
        clip = fs.wheel_clip
        if clip is None:
            return w
        if clip[0] == "absolute":
            return _minimum(w, float(clip[1]))
        slowest = _minimum(
            _minimum(v.wheel_radius_m * s["omega_fl"], v.wheel_radius_m * s["omega_fr"]),
            _minimum(v.wheel_radius_m * s["omega_rl"], v.wheel_radius_m * s["omega_rr"]),
        )
        return _minimum(w, float(clip[1]) * slowest + float(clip[2]))
    return fn


def _u_safe(s, fs: FeatureSet):
    return _maximum(s["u"], fs.u_min_mps)


def _corner_ay(sign_track: float, lever: str) -> Callable:
    # eq. 4.5: a_y,corner = a_y,CM ± T_w r^2 / 2 ± (a | -b) r_dot
    def fn(s, v, fs):
        arm = v.cg_to_front_m if lever == "a" else -v.cg_to_rear_m
        return s["ay"] + sign_track * 0.5 * v.track_m * s["r"] * s["r"] + arm * s["rdot"]
    return fn


QUANTITIES: dict[str, Quantity] = {
    **{f"ws_{c}": Quantity(_wheel_speed(c), "m/s") for c in CORNERS},
    "delta": Quantity(lambda s, v, fs: s["swa"] / v.steering_ratio, "rad"),
    "yaw_rate": Quantity(lambda s, v, fs: s["r"], "rad/s"),
    "ax": Quantity(lambda s, v, fs: s["ax"], "m/s^2"),
    "ay": Quantity(lambda s, v, fs: s["ay"], "m/s^2"),
    "m_ax": Quantity(lambda s, v, fs: v.mass_kg * s["ax"], "N"),
    "m_ay": Quantity(lambda s, v, fs: v.mass_kg * s["ay"], "N"),
    # eq. 4.1: v_dot = a_y - r u
    "m_vdot": Quantity(lambda s, v, fs: v.mass_kg * (s["ay"] - s["r"] * s["u"]), "N", needs_u=True),
    "iz_rdot": Quantity(lambda s, v, fs: v.yaw_inertia_kgm2 * s["rdot"], "N m"),
    "ay_fl": Quantity(_corner_ay(+1.0, "a"), "m/s^2"),
    "ay_fr": Quantity(_corner_ay(-1.0, "a"), "m/s^2"),
    "ay_rl": Quantity(_corner_ay(+1.0, "b"), "m/s^2"),
    "ay_rr": Quantity(_corner_ay(-1.0, "b"), "m/s^2"),
    "u": Quantity(lambda s, v, fs: s["u"], "m/s", needs_u=True),
    "ay_g": Quantity(lambda s, v, fs: s["ay"] / G_MPS2, "1"),
    "ax_g": Quantity(lambda s, v, fs: s["ax"] / G_MPS2, "1"),
    "ru_g": Quantity(lambda s, v, fs: s["r"] * s["u"] / G_MPS2, "1", needs_u=True),
    "vdot_g": Quantity(lambda s, v, fs: (s["ay"] - s["r"] * s["u"]) / G_MPS2, "1", needs_u=True),
    # eq. 4.3 without v: the kinematic parts of the axle slip angles
    "slip_f": Quantity(lambda s, v, fs: s["swa"] / v.steering_ratio - v.cg_to_front_m * s["r"] / _u_safe(s, fs),
                       "rad", needs_u=True),
    "slip_r": Quantity(lambda s, v, fs: v.cg_to_rear_m * s["r"] / _u_safe(s, fs), "rad", needs_u=True),
    "rdot_a_g": Quantity(lambda s, v, fs: s["rdot"] * v.cg_to_front_m / G_MPS2, "1"),
    "rdot_b_g": Quantity(lambda s, v, fs: s["rdot"] * v.cg_to_rear_m / G_MPS2, "1"),
    "prev": Quantity(lambda s, v, fs: s["prev"], "m/s"),
}

THESIS_WHEEL_CLIP = ("absolute", 150.0 * KPH)
RELATIVE_WHEEL_CLIP = ("relative", 1.5, 2.0)
WHEELS = tuple(f"ws_{c}" for c in CORNERS)

FEATURE_SETS: dict[str, FeatureSet] = {}


def register(fs: FeatureSet) -> FeatureSet:
    """Add a feature set to the registry (its name must be new)."""
    if fs.name in FEATURE_SETS:
        raise ValueError(f"feature set {fs.name!r} already registered")
    FEATURE_SETS[fs.name] = fs
    return fs


def get_feature_set(name_or_set: str | FeatureSet) -> FeatureSet:
    if isinstance(name_or_set, FeatureSet):
        return name_or_set
    try:
        return FEATURE_SETS[name_or_set]
    except KeyError:
        raise ValueError(f"unknown feature set {name_or_set!r}; known: {', '.join(FEATURE_SETS)}") from None


register(FeatureSet(
    "thesis_vx", "vx", (*WHEELS, "yaw_rate", "delta", "ax"), wheel_clip=THESIS_WHEEL_CLIP,
    description="Chapter 4.1.4: R_e*omega_i clipped at 150 kph, r, delta = swa/SR, a_x.",
))
register(FeatureSet(
    "thesis_vy", "vy",
    (*WHEELS, "delta", "m_ay", "m_vdot", "iz_rdot", "ay_fl", "ay_fr", "ay_rl", "ay_rr", "prev"),
    wheel_clip=THESIS_WHEEL_CLIP,
    description="Chapter 4.2.4: wheel speeds, delta, m*a_y, m*v_dot, I_z*r_dot (3-step difference), "
                "corner a_y of eq. 4.5, previous v_y.",
))
register(FeatureSet(
    "wheels_vx", "vx", (*WHEELS, "yaw_rate", "delta", "ax"), wheel_clip=RELATIVE_WHEEL_CLIP,
    description="Thesis longitudinal set with the wheel-speed clip relative to the slowest wheel "
                "(1.5 x slowest + 2 m/s) instead of 150 kph.",
))
register(FeatureSet(
    "kinematic_vy", "vy",
    ("u", "delta", "ay_g", "ru_g", "vdot_g", "slip_f", "slip_r", "rdot_a_g", "rdot_b_g", "ax_g", "prev",
     "ay_g_lag4", "ay_g_lag12", "ru_g_lag4", "ru_g_lag12"),
    description="Dimensionless/kinematic lateral set with a_y/g and r*u/g 0.1 s and 0.3 s back.",
))

DEFAULT_SETS = {"vx": "wheels_vx", "vy": "kinematic_vy"}
THESIS_SETS = {"vx": "thesis_vx", "vy": "thesis_vy"}


# ----------------------------------------------------------------------------------------------------


def rdot_weights(fs: FeatureSet, dt_s: float = DT_S) -> np.ndarray:
    """Causal weights w (shape (m,)), r_dot_k = sum_j w[j] * r_{k-j}, in rad/s^2 per rad/s."""
    method = fs.rdot[0]
    if method == "difference":
        n = int(fs.rdot[1])
        if n < 1:
            raise ValueError(f"feature set {fs.name!r}: difference rdot needs n_steps >= 1")
        w = np.zeros(n + 1)
        w[0], w[n] = 1.0 / (n * dt_s), -1.0 / (n * dt_s)
        return w
    from .derivatives import causal_derivative_weights

    return causal_derivative_weights(float(fs.rdot[1]), int(fs.rdot[2]), dt_s)


def _lagged(x: np.ndarray, lag: int) -> np.ndarray:
    """x shifted ``lag`` rows back, the first value held before the start."""
    if lag == 0:
        return x
    out = np.empty_like(x)
    out[lag:] = x[:-lag] if lag < len(x) else x[:0]
    out[:lag] = x[0]
    return out


def _rdot_series(r: np.ndarray, w: np.ndarray) -> np.ndarray:
    acc = np.zeros_like(r)
    for j in range(len(w)):
        acc = acc + w[j] * _lagged(r, j)
    return acc


def compute_features(
    df: pd.DataFrame,
    vehicle: VehicleConstants,
    feature_set: str | FeatureSet,
    u: np.ndarray | pd.Series | None = None,
    prev_target: np.ndarray | pd.Series | None = None,
) -> pd.DataFrame:
    """Feature table (one row per sample, columns ``feature_set.columns``) of a logged test.

    ``u`` (m/s, shape (n,)) defaults to the log's ``vx`` (reference data). ``prev_target`` (shape (n,)) is
    the previous-target value fed at each row; it defaults to the true target shifted one row back.
    """
    fs = get_feature_set(feature_set)
    missing = [c for c in RAW_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"compute_features: missing column(s) {', '.join(missing)}")
    return pd.DataFrame(feature_columns(log_arrays(df), vehicle, fs, u, prev_target), index=df.index)


def log_arrays(df: pd.DataFrame) -> dict[str, np.ndarray]:
    """The columns features are made of (:data:`RAW_COLUMNS`, and ``vx``/``vy`` where the log has them) as float
    arrays, taken from ``df`` once for every feature set of a store."""
    return {c: df[c].to_numpy(dtype=float) for c in (*RAW_COLUMNS, "vx", "vy") if c in df.columns}


def feature_columns(
    arrays: Mapping[str, np.ndarray],
    vehicle: VehicleConstants,
    feature_set: str | FeatureSet,
    u: np.ndarray | pd.Series | None = None,
    prev_target: np.ndarray | pd.Series | None = None,
) -> dict[str, np.ndarray]:
    """:func:`compute_features` on the log's columns as arrays (``arrays``: :func:`log_arrays`, each shape (n,)):
    one array per column of ``feature_set``."""
    fs = get_feature_set(feature_set)
    n = len(arrays["swa"])
    s = {c: arrays[c] for c in RAW_COLUMNS if c != "yaw_rate"}
    s["r"] = arrays["yaw_rate"]
    if u is None and fs.uses_u:
        if "vx" not in arrays:
            raise ValueError(f"compute_features: feature set {fs.name!r} needs u: pass u or a 'vx' column")
        u = arrays["vx"]
    s["u"] = np.zeros(n) if u is None else np.asarray(u, dtype=float)
    if prev_target is None and fs.uses_prev:
        if fs.target not in arrays:
            raise ValueError(f"compute_features: feature set {fs.name!r} needs the true {fs.target} column "
                             "or prev_target")
        prev_target = _lagged(arrays[fs.target], 1)
    s["prev"] = np.zeros(n) if prev_target is None else np.asarray(prev_target, dtype=float)
    if len(s["u"]) != n or len(s["prev"]) != n:
        raise ValueError("compute_features: u and prev_target must have one value per row")
    s["rdot"] = _rdot_series(s["r"], rdot_weights(fs)) if n else np.zeros(0)
    out = {}
    cache: dict[str, np.ndarray] = {}
    for feat, col in zip(fs.features, fs.columns):
        quantity, lag = split_lag(feat)
        if quantity not in cache:
            cache[quantity] = np.asarray(QUANTITIES[quantity].fn(s, vehicle, fs), dtype=float) * np.ones(n)
        out[col] = _lagged(cache[quantity], lag) if n else cache[quantity]
    return out


class FeatureStream:
    """Incremental twin of :func:`compute_features`: one sample in, one feature vector out.

    ``push`` takes the raw channels as floats and returns the features (shape (d,), store column order)
    computed with the same operations as the batch path. The quantities' histories share one flat list
    (newest first, each as deep as its largest lag + 1), from which the features are picked by one
    ``itemgetter``.
    """

    def __init__(self, vehicle: VehicleConstants, feature_set: str | FeatureSet) -> None:
        self.vehicle = vehicle
        self.fs = get_feature_set(feature_set)
        self._w = [float(x) for x in rdot_weights(self.fs)]
        plan = [split_lag(f) for f in self.fs.features]
        quantities = sorted({q for q, _ in plan})
        self._fns = [QUANTITIES[q].fn for q in quantities]
        depths = [max(lag for q2, lag in plan if q2 == q) + 1 for q in quantities]
        self._offsets = [sum(depths[:i]) for i in range(len(quantities))]
        self._size = sum(depths)
        self._runs = [(o, o + depth) for o, depth in zip(self._offsets, depths) if depth > 1]
        self._pick = itemgetter(*[self._offsets[quantities.index(q)] + lag for q, lag in plan])
        self._one = len(plan) == 1
        self.reset()

    def reset(self) -> None:
        self._hist: list[float] = []
        self._r_hist: list[float] = []

    def push(self, swa, omega_fl, omega_fr, omega_rl, omega_rr, ax, ay, r, u, prev) -> np.ndarray:
        if not self._r_hist:
            self._r_hist = [r] * len(self._w)
        else:
            self._r_hist.insert(0, r)
            self._r_hist.pop()
        rdot = 0.0
        for wj, rj in zip(self._w, self._r_hist):
            rdot = rdot + wj * rj
        s = {"swa": swa, "omega_fl": omega_fl, "omega_fr": omega_fr, "omega_rl": omega_rl, "omega_rr": omega_rr,
             "ax": ax, "ay": ay, "r": r, "u": u, "prev": prev, "rdot": rdot}
        v, fs, hist = self.vehicle, self.fs, self._hist
        if not hist:
            hist += [0.0] * self._size
            for fn, o in zip(self._fns, self._offsets):
                hist[o] = float(fn(s, v, fs))
            for a, b in self._runs:  # before the first sample: the first sample's values
                hist[a + 1:b] = [hist[a]] * (b - a - 1)
        else:
            for a, b in self._runs:  # age the histories by one sample
                hist[a + 1:b] = hist[a:b - 1]
            for fn, o in zip(self._fns, self._offsets):
                hist[o] = float(fn(s, v, fs))
        picked = self._pick(hist)
        return np.array([picked] if self._one else picked)


def store_columns(feature_sets) -> list[str]:
    """Union of the store columns of several feature sets, in first-seen order; checks they can share a store."""
    sets = [get_feature_set(f) for f in feature_sets]
    params = {fs.shared_params() for fs in sets}
    if len(params) > 1:
        raise ValueError("feature sets in one store must share rdot and u_min_mps: "
                         + ", ".join(f"{fs.name}={fs.shared_params()}" for fs in sets))
    cols: list[str] = []
    for fs in sets:
        cols += [c for c in fs.columns if c not in cols]
    return cols


__all__ = [
    "DEFAULT_SETS",
    "DT_S",
    "FEATURE_SETS",
    "G_MPS2",
    "QUANTITIES",
    "THESIS_SETS",
    "FeatureSet",
    "FeatureStream",
    "VehicleConstants",
    "compute_features",
    "feature_columns",
    "log_arrays",
    "get_feature_set",
    "rdot_weights",
    "register",
    "split_lag",
    "store_columns",
]
