"""Local reference selection: the unit ellipsoid (eqs. 3.12-3.15) with the KNN fallback of section 3.6.2.

In normalised coordinates X' (eq. 3.12) a reference point is inside the ellipsoid around x' when
sum_i ((x'_i - X'_i) / r_i)^2 <= 1. Scaling every axis by 1/r_i turns the ellipsoid into the Euclidean unit
ball, so membership and nearest neighbours are k-d tree queries in the scaled coordinates z = X' / r.
"Nearest" in the fallback is measured in the same scaled metric.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .importance import VARIANTS, span

RADIUS_RULES = ("inverse_square", "square", "inverse", "uniform")
F_FLOOR = 1e-6


@dataclass(frozen=True)
class SelectionSettings:
    """``radius_rule``: ``inverse_square`` r_i = r0 / F_i^2 (eq. 3.15), ``square`` r0 * F_i^2, ``inverse`` r0 / F_i,
    ``uniform`` r0. ``r0='auto'`` scales the ellipsoid so that around a median store point it holds
    ``auto_count`` other store points (seeded probe of ``auto_probes`` points). ``importance``: a variant of
    :mod:`estimator.importance`. Fewer than ``k_min`` points inside -> the ``k_min`` nearest; more than ``k_max``
    -> the ``k_max`` nearest. ``n_ellipsoid`` is exact up to ``k_max``; above it is reported as ``k_max + 1``
    ("more than k_max") unless ``exact_count`` (one more tree query, slow for large ellipsoids)."""

    r0: float | str = 0.015
    radius_rule: str = "inverse_square"
    importance: str = "pearson"
    k_min: int = 20
    k_max: int = 400
    exact_count: bool = False
    auto_count: int = 100
    auto_probes: int = 500
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.r0 == "auto" or (isinstance(self.r0, (int, float)) and self.r0 > 0)):
            raise ValueError(f"SelectionSettings: r0 must be positive or 'auto', got {self.r0!r}")
        if self.auto_count < 1 or self.auto_probes < 1:
            raise ValueError("SelectionSettings: auto_count and auto_probes must be >= 1")
        if self.radius_rule not in RADIUS_RULES:
            raise ValueError(f"SelectionSettings: radius_rule must be one of {RADIUS_RULES}, got {self.radius_rule!r}")
        if self.importance not in VARIANTS:
            raise ValueError(f"SelectionSettings: importance must be one of {VARIANTS}, got {self.importance!r}")
        if not 1 <= self.k_min <= self.k_max:
            raise ValueError(f"SelectionSettings: need 1 <= k_min <= k_max, got {self.k_min}, {self.k_max}")


UPPER = float(np.nextafter(1.0, 2.0))  # cKDTree's distance_upper_bound is strict; the ellipsoid includes its surface


def radii(F: np.ndarray, r0: float, rule: str = "inverse_square") -> np.ndarray:
    """Ellipsoid radii (shape (d,), normalised units) from importances F (eq. 3.13) by the chosen rule."""
    F = np.maximum(np.asarray(F, dtype=float), F_FLOOR)
    if rule == "inverse_square":
        r = r0 / F**2  # eq. 3.15
    elif rule == "square":
        r = r0 * F**2
    elif rule == "inverse":
        r = r0 / F
    elif rule == "uniform":
        r = np.full_like(F, r0)
    else:
        raise ValueError(f"unknown radius rule {rule!r}; known: {', '.join(RADIUS_RULES)}")
    return r


class EllipsoidSelector:
    """k-d tree over reference points X (shape (n, d), raw units) in the scaled coordinates z = (X - min) / (span r)."""

    def __init__(self, X: np.ndarray, lo: np.ndarray, hi: np.ndarray, r: np.ndarray) -> None:
        X = np.asarray(X, dtype=float)
        self.lo = np.asarray(lo, dtype=float)
        self.scale = 1.0 / (span(lo, hi) * np.asarray(r, dtype=float))
        self.Z = np.ascontiguousarray((X - self.lo) * self.scale)
        self.n = len(X)
        self.tree = cKDTree(self.Z)

    def scaled(self, x: np.ndarray) -> np.ndarray:
        """Scaled coordinates of raw feature vectors x (shape (..., d))."""
        return (np.asarray(x, dtype=float) - self.lo) * self.scale

    def count(self, z: np.ndarray) -> int:
        """Number of reference points inside the unit ellipsoid around z."""
        return int(self.tree.query_ball_point(z, 1.0, return_length=True))

    def nearest(self, z: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest points (scaled metric): distances and indices, shape (k,), ascending."""
        k = min(k, self.n)
        d, i = self.tree.query(z, k)
        return np.atleast_1d(d), np.atleast_1d(i)

    def select(self, z: np.ndarray, k_min: int, k_max: int, exact_count: bool = False
               ) -> tuple[np.ndarray, np.ndarray, int]:
        """Section 3.6.2: distances, indices (ascending) of the points used, and the count inside the ellipsoid."""
        d, i = self.tree.query(z, k_max + 1, distance_upper_bound=UPPER)
        n_in = int(np.searchsorted(d, np.inf))
        if n_in < k_min:
            d, i = self.nearest(z, k_min)
            return d, i, n_in
        if n_in <= k_max:
            return d[:n_in], i[:n_in], n_in
        return d[:k_max], i[:k_max], (self.count(z) if exact_count else k_max + 1)

    def neighbours(self, z: np.ndarray, k: int, k_max: int, exact_count: bool = False
                   ) -> tuple[np.ndarray, np.ndarray, int]:
        """The k nearest (GPR) and the ellipsoid count, capped at k_max + 1 as in :meth:`select`."""
        d, i = self.tree.query(z, max(k, k_max + 1), distance_upper_bound=UPPER)
        n_in = int(np.searchsorted(d, np.inf))
        n_ell = self.count(z) if exact_count and n_in > k_max else min(n_in, k_max + 1)
        if n_in >= k:
            return d[:k], i[:k], n_ell
        d, i = self.nearest(z, k)
        return d, i, n_ell


def auto_r0(X: np.ndarray, lo: np.ndarray, hi: np.ndarray, shape: np.ndarray, count: int, probes: int,
            seed: int) -> float:
    """r0 such that the ellipsoid r0 * shape around the median store point holds ``count`` other points."""
    Z = (np.asarray(X, dtype=float) - lo) / (span(lo, hi) * shape)
    rng = np.random.default_rng(seed)
    probe = rng.choice(len(Z), size=min(probes, len(Z)), replace=False)
    k = min(count + 1, len(Z))
    d, _ = cKDTree(Z).query(Z[probe], k)
    return max(float(np.median(d[:, -1] if d.ndim == 2 else d)), 1e-12)


def select_brute_force(Xn: np.ndarray, xn: np.ndarray, r: np.ndarray, k_min: int, k_max: int
                       ) -> tuple[np.ndarray, int]:
    """Reference selection by exhaustive search in normalised coordinates: (indices in distance order, count inside)."""
    q = (((np.asarray(Xn) - np.asarray(xn)) / r) ** 2).sum(axis=1)
    n_ell = int((q <= 1.0).sum())
    k = min(max(n_ell, k_min), k_max, len(q))  # the k nearest, ascending
    order = np.argsort(q, kind="stable")[:k]
    return order, n_ell


__all__ = ["SelectionSettings", "RADIUS_RULES", "radii", "auto_r0", "EllipsoidSelector", "select_brute_force"]
