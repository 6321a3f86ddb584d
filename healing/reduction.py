"""K-means data reduction of a reference set (thesis section 3.5.1).

The points are partitioned by K-means into k clusters; every cluster holding more than the cluster threshold
n / k points loses its excess, chosen at random; clustering and trimming are repeated on what is left until the
size converges. Dense regions (straight running, zero steering) are thinned hard, sparse regions (the edges,
where the kernel estimators need every point) keep nearly all their points.

Rules (``ReductionSettings``):

* clusters: k = 50 above 2000 points (the thesis); at or below, k = max(2, n // 40), i.e. about 40 points per
  cluster, which joins the two rules continuously at n = 2000. Sets of fewer than 4 points are kept whole.
* threshold: floor(n / k) points per cluster, k and the threshold fixed from the size n of the input (the
  thesis determines both before the reduction begins); each iteration re-clusters what is left (a new seed) and
  trims the clusters above the threshold. (Recomputing n / k every iteration never converges: K-means
  clusters are not of equal size, so every iteration would trim again, down to a few hundred points.)
* convergence: stop after an iteration that removes fewer than 0.5 % of the points it started with (or none),
  or after ``max_iterations`` iterations.
* the rows that hold a column's minimum or maximum are never deleted (``keep_extremes``), so the reduced set
  spans the range of every feature.
* seeded: the same input and settings give the same kept rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd


@dataclass(frozen=True)
class ReductionSettings:
    """Parameters of the reduction; see the module docstring for the rules."""

    k_large: int = 50  # clusters above ``large_above`` points (thesis)
    large_above: int = 2000
    points_per_cluster_small: int = 40  # k = max(2, n // 40) at or below ``large_above`` points
    max_iterations: int = 25
    min_removed_share: float = 0.005  # converged: an iteration removed fewer than this share of the points
    keep_extremes: bool = True  # never delete a row holding a column's min or max
    minibatch_above: int = 50_000  # MiniBatchKMeans above this many points, Lloyd KMeans (n_init=1) below
    seed: int = 0

    def clusters_for(self, n_points: int) -> int:
        """Number of clusters k for a set of ``n_points``."""
        if n_points > self.large_above:
            return self.k_large
        return max(2, n_points // self.points_per_cluster_small)


CHUNK_ROWS = 1 << 16  # rows per block of the whole-array passes (finite check, extremes, compaction)


def _labels(x: np.ndarray, k: int, settings: ReductionSettings, seed: int) -> np.ndarray:
    from sklearn.cluster import KMeans, MiniBatchKMeans

    if len(x) > settings.minibatch_above:
        km = MiniBatchKMeans(n_clusters=k, n_init=1, random_state=seed, batch_size=8192, max_iter=50,
                             max_no_improvement=5, reassignment_ratio=0.01)
    else:
        km = KMeans(n_clusters=k, n_init=1, random_state=seed, max_iter=100, tol=1e-4)
    return km.fit_predict(x)


def _first_extreme(x: np.ndarray, arg, pick) -> np.ndarray:
    """``arg(x, axis=0)`` (np.argmin or np.argmax; shape (d,)) one block of rows at a time: numpy's own reduction
    along axis 0 of a C-ordered array copies the whole array. The first row holding the extreme wins, as in numpy
    (finite x)."""
    best_i = best_v = None
    for i in range(0, len(x), CHUNK_ROWS):
        block = x[i:i + CHUNK_ROWS]
        j = arg(block, axis=0)
        v = block[j, np.arange(x.shape[1])]
        if best_i is None:
            best_i, best_v = j + i, v
            continue
        better = pick(v, best_v) & (v != best_v)
        best_i, best_v = np.where(better, j + i, best_i), np.where(better, v, best_v)
    return best_i


def _extreme_rows(x: np.ndarray) -> np.ndarray:
    """Sorted rows holding a column's minimum or maximum (the first such row of each)."""
    return np.unique(np.concatenate([_first_extreme(x, np.argmin, np.less),
                                     _first_extreme(x, np.argmax, np.greater)]))


def _all_finite(x: np.ndarray) -> bool:
    """``np.isfinite(x).all()`` one block of rows at a time (no (n, d) boolean temporary)."""
    return all(np.isfinite(x[i:i + CHUNK_ROWS]).all() for i in range(0, len(x), CHUNK_ROWS))


def _compact(x: np.ndarray, n: int, mask: np.ndarray) -> int:
    """Move the rows ``x[:n][mask]`` to the front of ``x`` in place, in order; their count.

    Equals ``x[:n][mask]`` without a second (n, d) array: every block's kept rows are written at or before the
    block's own start, so no row is overwritten before it is read."""
    w = 0
    for i in range(0, n, CHUNK_ROWS):
        block = x[i:min(i + CHUNK_ROWS, n)][mask[i:i + CHUNK_ROWS]]
        x[w:w + len(block)] = block
        w += len(block)
    return w


def reduce(x: np.ndarray, settings: ReductionSettings = ReductionSettings(), *,
           overwrite_x: bool = False) -> np.ndarray:
    """Sorted indices of the rows of ``x`` (n, d; normalised features) kept by the K-means reduction.

    Memory: one C-ordered float64 (n, d) array (``x`` itself with ``overwrite_x`` when it is one, else a copy),
    whose front rows are compacted in place to the rows still kept before every clustering; ``overwrite_x``
    leaves ``x``'s contents undefined."""
    x = np.asarray(x)
    if x.ndim != 2:
        raise ValueError(f"reduce needs a 2-d array (n, d), got shape {x.shape}")
    n0 = len(x)
    work = x if (overwrite_x and x.dtype == np.float64 and x.flags.c_contiguous and x.flags.writeable) \
        else np.array(x, dtype=float, order="C")
    if not _all_finite(work):
        raise ValueError("reduce needs finite features")
    keep = np.arange(n0)
    if n0 < 4:
        return keep
    protected = np.zeros(n0, dtype=bool)
    if settings.keep_extremes:
        protected[_extreme_rows(work)] = True
    seeds = np.random.SeedSequence(settings.seed).spawn(settings.max_iterations)
    k = settings.clusters_for(n0)
    threshold = max(1, n0 // k)
    for it in range(settings.max_iterations):
        n = len(keep)  # work[:n] holds the rows keep, in order
        if n <= k:
            break
        labels = _labels(work[:n], k, settings, seed=int(seeds[it].generate_state(1)[0] % (2 ** 31)))
        rng = np.random.default_rng(seeds[it])
        order = np.argsort(labels, kind="stable")
        bounds = np.searchsorted(labels[order], np.arange(k + 1))
        drop = []
        for c in range(k):
            members = order[bounds[c]:bounds[c + 1]]
            excess = len(members) - threshold
            if excess <= 0:
                continue
            free = members[~protected[keep[members]]]
            drop.append(rng.choice(free, size=min(excess, len(free)), replace=False))
        removed = int(sum(len(d) for d in drop))
        converged = removed == 0 or removed < settings.min_removed_share * n
        if removed:
            mask = np.ones(n, dtype=bool)
            mask[np.concatenate(drop)] = False
            keep = keep[mask]
            if not converged:
                _compact(work, n, mask)
        if converged:
            break
    return np.sort(keep)


def normalise(frame: pd.DataFrame, columns: Sequence[str]) -> tuple[np.ndarray, dict[str, tuple[float, float]]]:
    """Min–max normalised features (x - min) / (max - min) (shape (n, d), C order) and the bounds per column (a
    constant column -> 0); built one column at a time, so the only (n, d) array is the result."""
    columns = list(columns)
    out = np.empty((len(frame), len(columns)), dtype=float)
    bounds = {}
    for j, c in enumerate(columns):
        col = frame[c].to_numpy(dtype=float)
        lo, hi = col.min(), col.max()
        out[:, j] = (col - lo) / (hi - lo if hi > lo else 1.0)
        bounds[c] = (float(lo), float(hi))
    return out, bounds


def reduce_frame(frame: pd.DataFrame, columns: Sequence[str],
                 settings: ReductionSettings = ReductionSettings()) -> pd.DataFrame:
    """The rows of ``frame`` kept by ``reduce`` on its min–max normalised ``columns`` (original index kept)."""
    x, _ = normalise(frame, columns)
    keep = reduce(x, settings, overwrite_x=True)
    del x
    return frame.iloc[keep]


__all__ = ["ReductionSettings", "normalise", "reduce", "reduce_frame"]

