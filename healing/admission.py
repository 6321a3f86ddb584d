"""Which generated rows a healed store admits: only those where the base store is sparse for them.

The thesis heals because the reference is *sparse* where the test goes (6.3, 6.4); it never meant to overwrite
dense, correct regions. Merged whole, a manifold of steady near-limit cornering crowds the neighbourhoods of mild
tests that the base store already answers (README: a 70 kph step steer 0.024 -> 0.137 m/s). So a generated row is
admitted only where the base store is thin around it.

Density is measured in the space the estimator selects in: the base store's min-max normalised features of the
target's feature set, scaled by the ellipsoid radii of the estimator fitted on that store (``r0 / F_i^2``, eq. 3.14,
so that distance 1 is the selection ellipsoid's boundary), less the previous-target feature. That one is the
simulator's own answer (a row's previous v_y), not a measurement: with it, a generated row that disagrees with a
dense, right base about v_y would look "sparse" and be admitted, which is how a manifold overruled the mild tests
(the recursion then settles on the simulator's branch). The density of a point is read from d_k, the distance to
its k-th nearest base row (k = 20, the thesis's k_min: d_k < 1 means the ellipsoid already holds k base rows).
The base store's own density distribution is d_k of a seeded sample of base rows to the other base rows; a
generated row is admitted when its d_k exceeds the ``quantile`` of that distribution, i.e. when the base store is
sparser around it than around that share of its own rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from velheal.estimator import KernelEstimator, ReferenceStore
from velheal.estimator.features import split_lag
from velheal.estimator.selection import RotatedTree, kth_nearest_sqdist, rotated_tree

ADMISSION_RULES = ("sparse", "all")


@dataclass(frozen=True)
class AdmissionSettings:
    """``rule``: ``sparse`` (admit where the base is thin) or ``all`` (admit every row, as before);
    ``quantile``: share of the base store's own rows that are denser than an admitted row's surroundings;
    ``k``: the neighbour whose distance measures density; ``reference_sample``: base rows whose d_k make the
    reference distribution (seeded by ``seed``)."""

    rule: str = "sparse"
    target: str = "vy"
    quantile: float = 0.5
    k: int = 20
    reference_sample: int = 20_000
    seed: int = 0

    def __post_init__(self) -> None:
        if self.rule not in ADMISSION_RULES:
            raise ValueError(f"admission rule must be one of {ADMISSION_RULES}, got {self.rule!r}")
        if self.target not in ("vx", "vy"):
            raise ValueError(f"admission target must be 'vx' or 'vy', got {self.target!r}")
        if not 0.0 <= self.quantile <= 1.0:
            raise ValueError(f"admission quantile must lie in [0, 1], got {self.quantile!r}")
        if self.k < 1 or self.reference_sample < 1:
            raise ValueError("admission k and reference_sample must be at least 1")

    def as_dict(self) -> dict:
        return {"rule": self.rule, "target": self.target, "quantile": self.quantile, "k": self.k,
                "reference_sample": self.reference_sample, "seed": self.seed}


@dataclass(frozen=True)
class Admission:
    """The verdict on each generated row: ``admitted`` (shape (n,), bool), its density distance ``d_k``
    (shape (n,), scaled units; NaN under rule ``all``) and the ``threshold`` d_k it had to exceed."""

    admitted: np.ndarray
    d_k: np.ndarray
    threshold: float

    @property
    def n_admitted(self) -> int:
        return int(self.admitted.sum())

    @property
    def n_refused(self) -> int:
        return int(len(self.admitted) - self.admitted.sum())


def measured_axes(estimator: KernelEstimator) -> np.ndarray:
    """Indices of the feature set's columns that are measurements (every feature but the previous target)."""
    return np.array([i for i, f in enumerate(estimator.feature_set.features) if split_lag(f)[0] != "prev"],
                    dtype=np.int64)


def kth_distance(tree: RotatedTree, Z: np.ndarray, k: int, *, exclude_self: bool) -> np.ndarray:
    """Distance (shape (n,)) from each point of Z (shape (n, d)) to its k-th nearest point of ``tree``;
    ``exclude_self``: Z are points of the tree themselves, whose zero distance to themselves is skipped.
    The estimator's own k-d tree (:func:`~velheal.estimator.selection.kth_nearest_sqdist`): cKDTree's distances
    to the last bit, and 16x faster for generated rows far from the base (best first, not depth first)."""
    k_eff = min(k + int(exclude_self), len(tree.arrays[1]))
    if len(Z) == 0:
        return np.empty(0)
    return np.sqrt(kth_nearest_sqdist(tree, Z, k_eff))


@dataclass(frozen=True)
class DensitySpace:
    """The base store's rows in the measured axes of the estimator's scaled space (``Z``, shape (n, d)), their
    k-d ``tree``, and ``scaled(rows)``: the same coordinates of store rows (a DataFrame with the set's columns)."""

    estimator: KernelEstimator
    axes: np.ndarray
    Z: np.ndarray
    tree: RotatedTree

    @classmethod
    def of(cls, base: ReferenceStore, target: str) -> DensitySpace:
        # the default NW estimator's scaled space; its speed from the log, so that no vx estimator is fitted too
        est = KernelEstimator(target, "nw", "default", speed="log").fit(base)
        axes = measured_axes(est)
        Z = np.ascontiguousarray(est.selector_.Z[:, axes])
        return cls(est, axes, Z, rotated_tree(Z))

    def scaled(self, rows: pd.DataFrame) -> np.ndarray:
        X = rows[list(self.estimator.feature_set.columns)].to_numpy(dtype=float)
        return np.ascontiguousarray(self.estimator.selector_.scaled(X)[:, self.axes])


def admit(base: ReferenceStore, added: pd.DataFrame, settings: AdmissionSettings = AdmissionSettings()
          ) -> Admission:
    """Decide, row by row, whether ``added`` (store rows, all columns) enters a store built on ``base``."""
    n = len(added)
    if settings.rule == "all" or n == 0:
        return Admission(np.ones(n, dtype=bool), np.full(n, np.nan), float("nan"))
    space = DensitySpace.of(base, settings.target)
    rng = np.random.default_rng(settings.seed)
    m = min(settings.reference_sample, len(space.Z))
    probe = np.sort(rng.choice(len(space.Z), size=m, replace=False))
    ref = kth_distance(space.tree, space.Z[probe], settings.k, exclude_self=True)
    threshold = float(np.quantile(ref, settings.quantile))
    d_k = kth_distance(space.tree, space.scaled(added), settings.k, exclude_self=False)
    return Admission(d_k > threshold, d_k, threshold)


__all__ = ["ADMISSION_RULES", "Admission", "AdmissionSettings", "DensitySpace", "admit", "kth_distance",
           "measured_axes"]
