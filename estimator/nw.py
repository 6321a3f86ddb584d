"""Nadaraya–Watson regression with a multivariate Gaussian kernel (eqs. 3.1, 3.5) on the selected neighbours.

The kernel matrix is H = h^2 diag((span_i r_i)^2) in raw units, i.e. an isotropic Gaussian of bandwidth h in the
scaled coordinates of :mod:`estimator.selection`; the normalising constant of eq. 3.5 cancels in eq. 3.1.

Bandwidth rules: ``median`` (default) h = c * median scaled distance of the used neighbours (a k-NN "balloon"
bandwidth that follows the local density and the 20/400 fallback), ``fixed`` h = c (ellipsoid units).
The factor c is checked by leave-whole-tests-out cross-validation (:func:`estimator.validation.cross_validate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from velheal.jitcache import load_without_refresh

from .selection import MODE_SELECT, _tree_query, scaled_point

BANDWIDTH_RULES = ("median", "fixed")
H_FLOOR = 1e-9


@dataclass(frozen=True)
class NWSettings:
    bandwidth_rule: str = "median"
    bandwidth_factor: float = 1.0

    def __post_init__(self) -> None:
        if self.bandwidth_rule not in BANDWIDTH_RULES:
            raise ValueError(f"NWSettings: bandwidth_rule must be one of {BANDWIDTH_RULES}, got {self.bandwidth_rule!r}")
        if not self.bandwidth_factor > 0:
            raise ValueError(f"NWSettings: bandwidth_factor must be positive, got {self.bandwidth_factor}")


@numba.njit(cache=True)
def nw_from_distances(d: np.ndarray, y: np.ndarray, h: float) -> float:
    """Eq. 3.1 with the Gaussian kernel of scaled distances d (shape (k,), ascending) and targets y (shape (k,))."""
    d0 = d[0] * d[0]
    inv = 0.5 / (h * h)
    num = 0.0
    den = 0.0
    for j in range(d.shape[0]):
        w = math.exp(-(d[j] * d[j] - d0) * inv)
        num += w * y[j]
        den += w
    return num / den


def bandwidth(d: np.ndarray, settings: NWSettings) -> float:
    """h in scaled units from the ascending neighbour distances d (shape (k,))."""
    if settings.bandwidth_rule == "median":
        h = settings.bandwidth_factor * float(d[len(d) // 2])
    else:
        h = settings.bandwidth_factor
    return max(h, H_FLOOR)


@numba.njit(cache=True)
def nw_tree_step(x, lo, hi, slo, scale, tree, y, k_min, k_max, guess, median, factor):
    """One streaming NW estimate in a single call, the same floats as the step by step path: extrapolation
    flag (x outside [lo, hi]), scaled z = (x - slo) * scale, the section 3.6.2 selection by
    :func:`estimator.selection._tree_query` (``tree``: :attr:`RotatedTree.arrays`, ``guess`` as there),
    :func:`bandwidth` (``median`` rule or fixed, times ``factor``) and :func:`nw_from_distances`.
    Returns (estimate, ellipsoid count capped at k_max + 1, points used, extrapolating, squared (k_max + 1)-th
    distance or -1, z finite); a non-finite z returns NaN and False without a search."""
    z, extrapolating, finite = scaled_point(x, lo, hi, slo, scale)
    if not finite:
        return math.nan, 0, 0, extrapolating, -1.0, False
    idx, d2, n_ell, dcap2 = _tree_query(tree, z, MODE_SELECT, k_min, k_max, guess)
    k = idx.shape[0]
    dist = np.sqrt(d2)
    h = factor * dist[k // 2] if median else factor
    h = max(h, H_FLOOR)
    yk = np.empty(k)
    for j in range(k):
        yk[j] = y[idx[j]]
    return nw_from_distances(dist, yk, h), n_ell, k, extrapolating, dcap2, True


load_without_refresh(*list(globals().values()))  # cached builds load without numba's registries

__all__ = ["BANDWIDTH_RULES", "NWSettings", "bandwidth", "nw_from_distances", "nw_tree_step"]
