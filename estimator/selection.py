"""Local reference selection: the unit ellipsoid (eqs. 3.12-3.15) with the KNN fallback of section 3.6.2.

In normalised coordinates X' (eq. 3.12) a reference point is inside the ellipsoid around x' when
sum_i ((x'_i - X'_i) / r_i)^2 <= 1. Scaling every axis by 1/r_i turns the ellipsoid into the Euclidean unit
ball, so membership and nearest neighbours are k-d tree queries in the scaled coordinates z = X' / r.
"Nearest" in the fallback is measured in the same scaled metric.

Selection semantics (the reference every path reproduces exactly): squared distances as scipy's cKDTree
computes them (:func:`sqdist`), a point is inside when its squared distance is below ``UPPER**2`` (cKDTree's
strict ``distance_upper_bound``), neighbours are ordered by (distance, index). :class:`EllipsoidSelector`
answers with :class:`RotatedTree`, a numba k-d tree in the principal axes of the scaled points, searched best
first (a heap of nodes by box distance, :func:`_knn`); nodes split along their axis of largest variance near
the middle of its range. Its leaves are blocks of 32 points stored coordinate-major, whose distances are
computed across the block with :func:`_sqdist1`'s operations in the original coordinates (the same floats); the
rotation only prunes (widened by a rounding bound), so its answers equal the exhaustive search's, ties
included; the final 401 are radix sorted (:func:`_sort_pairs`). It is the one selection engine; scipy's tree
remains only for the exact ellipsoid count (:meth:`~EllipsoidSelector.count`, ``exact_count``), the GPR
density probe and :func:`auto_r0`. Stores are finite (the store refuses non-finite values).
:func:`estimator.nw.nw_tree_step` runs a whole streaming NW estimate (scaling, this query, the kernel mean) in
one numba call, :func:`estimator.gpr.gpr_tree_step` a whole GPR estimate (the query, the fit, the interval).

:class:`StreamSelector` is the streaming front of the same tree: it remembers the previous answer and
passes a first search radius for the next query (:meth:`StreamSelector.next_guess`), which changes the speed
only, never a result. (Measured and dropped: a warm-started radius search in a k-d tree in the original axes,
4.5x slower than the rotated tree on the 40 000-row benchmark store; a candidate cache around an earlier
query point, certified by the triangle inequality, hit 40 % at M = 1536: 40 Hz samples move about half an
ellipsoid radius per step in 15 scaled dimensions, while the radius of the M nearest grows only as M^(1/15).)
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np
from scipy.spatial import cKDTree
from velheal.jitcache import load_without_refresh

from .importance import VARIANTS, span

RADIUS_RULES = ("inverse_square", "square", "inverse", "uniform")
F_FLOOR = 1e-6


@dataclass(frozen=True)
class SelectionSettings:
    """``radius_rule``: ``inverse_square`` r_i = r0 / F_i^2 (eq. 3.15), ``square`` r0 * F_i^2, ``inverse`` r0 / F_i,
    ``uniform`` r0. ``r0='auto'`` scales the ellipsoid so that around a median store point it holds
    ``auto_count`` other store points (a probe of ``auto_probes`` points seeded by ``auto_seed``). ``importance``: a variant of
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
    auto_seed: int = 0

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
UPPER2 = UPPER * UPPER  # cKDTree compares squared distances with the squared bound
MODE_SELECT, MODE_NEIGHBOURS = 0, 1
UNIT_MARGIN = 1.0 + 1e-9  # a candidate set certifies the ellipsoid count when it holds every point this close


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


@numba.njit(cache=True)
def _sqdist1(Z: np.ndarray, j: int, z: np.ndarray) -> float:
    """Squared distance of row j of Z to z, summed in cKDTree's order (four partial sums over blocks of four
    coordinates, then the rest), so that it equals the tree's to the last bit."""
    d = Z.shape[1]
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    a3 = 0.0
    i = 0
    while i + 4 <= d:
        t0 = z[i] - Z[j, i]
        t1 = z[i + 1] - Z[j, i + 1]
        t2 = z[i + 2] - Z[j, i + 2]
        t3 = z[i + 3] - Z[j, i + 3]
        a0 += t0 * t0
        a1 += t1 * t1
        a2 += t2 * t2
        a3 += t3 * t3
        i += 4
    s = a0 + a1 + a2 + a3
    while i < d:
        t = z[i] - Z[j, i]
        s += t * t
        i += 1
    return s


@numba.njit(cache=True)
def sqdist(Z: np.ndarray, z: np.ndarray, out: np.ndarray) -> None:
    """Squared distances (cKDTree's arithmetic) of the rows of Z (shape (m, d)) to z into out (shape (m,))."""
    for j in range(Z.shape[0]):
        out[j] = _sqdist1(Z, j, z)


@numba.njit(cache=True)
def _choose(d2: np.ndarray, idx: np.ndarray, rho: float, mode: int, k_a: int, k_max: int):
    """The selection among candidate points (squared distances d2, store indices idx, any order) that hold
    every store point closer than ``rho`` to the query. Returns (indices in (distance, index) order, their
    squared distances, ellipsoid count capped at k_max + 1, ok, squared distance of the (k_max + 1)-th
    candidate when more than k_max are inside, else -1); ok is False when the candidates cannot certify the
    exact answer. ``mode`` 0: section 3.6.2 with k_a = k_min; 1: the k_a nearest (GPR)."""
    m = d2.shape[0]
    n_in = 0
    for j in range(m):
        if d2[j] < UPPER2:
            n_in += 1
    empty_i = np.empty(0, dtype=np.int64)
    empty_d = np.empty(0)
    capped = n_in > k_max
    if capped:
        n_ell = k_max + 1
    elif rho >= UNIT_MARGIN:
        n_ell = n_in
    else:
        return empty_i, empty_d, 0, False, -1.0
    if mode == 0:
        k = k_max if capped else (max(n_in, k_a))
    else:
        k = k_a
    if k > m or k < 1:
        return empty_i, empty_d, 0, False, -1.0
    kk = max(k, k_max + 1) if capped else k  # sorted prefix needed
    if m > 2 * kk + 64:  # keep the sort small: only the candidates up to the kk-th distance
        t = np.partition(d2.copy(), kk - 1)[kk - 1]
        c = 0
        for j in range(m):
            if d2[j] <= t:
                c += 1
        sub_d = np.empty(c)
        sub_i = np.empty(c, dtype=np.int64)
        c = 0
        for j in range(m):
            if d2[j] <= t:
                sub_d[c] = d2[j]
                sub_i[c] = idx[j]
                c += 1
    else:
        sub_d = d2
        sub_i = idx
    order = np.argsort(sub_d, kind="mergesort")
    n = order.shape[0]
    i = 0
    while i < n - 1:  # equal distances: ascending store index
        j = i + 1
        while j < n and sub_d[order[j]] == sub_d[order[i]]:
            j += 1
        if j - i > 1:
            run = order[i:j].copy()
            order[i:j] = run[np.argsort(sub_i[run], kind="mergesort")]
        i = j
    t = sub_d[order[k - 1]]
    if not t < (rho * rho if rho > 0.0 else -1.0):
        return empty_i, empty_d, 0, False, -1.0
    sel = order[:k]
    dcap2 = sub_d[order[k_max]] if capped else -1.0
    return sub_i[sel], sub_d[sel], n_ell, True, dcap2


SIDE = 4096  # side buffer of a guessed search (:func:`_knn`); on overflow it restarts unguessed
TREE_LEAF = 32  # points per leaf block of the rotated tree; speed against 32: 8 0.86x, 16 0.93x, 24 0.97x, 48 0.96x
ROT_TOL = 1e-12  # |rotated - original distance| <= ROT_TOL (1 + |z - c| + max_j |Z_j - c|); ~1e-14 in practice
NO_GUESS = -1.0
TREE_GUESS = 1.2  # first radius of a tree query / previous (k_max + 1)-th distance; speed only, 1.0-1.3 equal


@numba.njit(cache=True)
def _kth_smallest(vals, size, k, scratch):
    """The k-th smallest (0-based) of vals[:size], by quickselect on ``scratch`` (np.partition's compiled
    implementation took 8 of the tree build's 15 s of first compile)."""
    a = scratch
    for i in range(size):
        a[i] = vals[i]
    lo, hi = 0, size - 1
    while lo < hi:
        mid = (lo + hi) // 2  # median of three as the pivot
        x, y, z = a[lo], a[mid], a[hi]
        pivot = max(min(x, y), min(max(x, y), z))
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            return a[k]
    return a[k]


@numba.njit(cache=True)
def _build_tree(Zr, leaf, dp):
    """The nodes of :class:`RotatedTree` over the rotated points Zr (shape (n, d)), breadth first: a node of more
    than ``leaf`` points splits along its axis of largest variance, near the middle of that axis's range, snapped
    to whole leaf blocks with each child at least a quarter of them (boxes hug the manoeuvre trajectories the
    store is made of; against the widest axis cut at the median it visits fewer leaves: 1.5x faster); identical
    points split anyway, so a leaf is never more than one block. Returns perm (store index of each tree
    position), child (first child of a node, -1 for a leaf; the second follows it), start, end (the node's
    positions) and box (its min over ``[:d]``, max over ``[dp:dp + d]``). Compiled, on one copy of the points
    kept in tree order (the memory the numpy loop's root node took): that loop cost 1.1 s on the 113 892-row base
    store, paid by every process that estimates on it."""
    n, d = Zr.shape
    cap = 2 * (n // leaf + 1) + 1
    perm = np.arange(n, dtype=np.int64)
    P = Zr.copy()  # the points in tree order: P[i] = Zr[perm[i]]
    start = np.zeros(cap, dtype=np.int64)
    end = np.zeros(cap, dtype=np.int64)
    child = np.full(cap, -1, dtype=np.int64)
    end[0] = n
    m = 1
    q = 0
    mean = np.empty(d)
    var = np.empty(d)
    vals = np.empty(n)
    scratch = np.empty(n)
    tmp_i = np.empty(n, dtype=np.int64)
    while q < m:
        s0, e0 = start[q], end[q]
        size = e0 - s0
        if size > leaf:
            blocks = -(-size // leaf)
            for a in range(d):
                mean[a] = 0.0
                var[a] = 0.0
            for i in range(s0, e0):
                for a in range(d):
                    mean[a] += P[i, a]
            for a in range(d):
                mean[a] /= size
            for i in range(s0, e0):
                for a in range(d):
                    dev = P[i, a] - mean[a]
                    var[a] += dev * dev
            ax = -1
            best = 0.0
            for a in range(d):
                if var[a] > best:
                    best = var[a]
                    ax = a
            if ax >= 0:
                lo = np.inf
                hi = -np.inf
                for i in range(s0, e0):
                    v = P[i, ax]
                    vals[i - s0] = v
                    lo = min(lo, v)
                    hi = max(hi, v)
                half = 0.5 * (lo + hi)
                below = 0
                for i in range(size):
                    if vals[i] < half:
                        below += 1
                least = max(1, (blocks + 3) // 4)
                mid = leaf * min(max(int(np.round(below / leaf)), least), blocks - least)
                # the mid smallest to the left (ties at the cut in position order), each side in position order
                cut = _kth_smallest(vals, size, mid - 1, scratch)
                n_less = 0
                for i in range(size):
                    if vals[i] < cut:
                        n_less += 1
                ties = mid - n_less
                left = 0
                right = mid
                for i in range(size):
                    v = vals[i]
                    if v < cut or (v == cut and ties > 0):
                        if v == cut:
                            ties -= 1
                        j = left
                        left += 1
                    else:
                        j = right
                        right += 1
                    tmp_i[j] = perm[s0 + i]
                for i in range(size):  # P's rows gathered again in the new order (no second (n, d) array)
                    r = tmp_i[i]
                    perm[s0 + i] = r
                    for a in range(d):
                        P[s0 + i, a] = Zr[r, a]
            else:
                mid = leaf * -(-blocks // 2)
            child[q] = m
            start[m], end[m] = s0, s0 + mid
            start[m + 1], end[m + 1] = s0 + mid, e0
            m += 2
        q += 1
    box = np.zeros((m, 2 * dp))
    for k in range(m - 1, -1, -1):  # children come after their parent: leaves from their points, then unions
        c = child[k]
        for a in range(d):
            if c < 0:
                lo = np.inf
                hi = -np.inf
                for i in range(start[k], end[k]):
                    lo = min(lo, P[i, a])
                    hi = max(hi, P[i, a])
            else:
                lo = min(box[c, a], box[c + 1, a])
                hi = max(box[c, dp + a], box[c + 1, dp + a])
            box[k, a] = lo
            box[k, dp + a] = hi
    return perm, child[:m].copy(), start[:m].copy(), end[:m].copy(), box


class RotatedTree:
    """Exact k-nearest search of :class:`EllipsoidSelector`: a k-d tree in the principal axes of the scaled
    points (distances are rotation invariant; the axes of correlated history lags make its boxes tight),
    searched best first (:func:`_knn`).

    The rotation only prunes: every distance it reports is :func:`_sqdist1`'s arithmetic in the original
    scaled coordinates (:func:`_leaf_sqdist`, one leaf at a time), and a node is skipped only when its box,
    widened by the rotation's rounding bound (:data:`ROT_TOL`), is farther than the current k-th distance.
    Splits fall on multiples of ``leaf`` so that every leaf but the last is one full block of
    ``blocks[b, axis, lane]`` (coordinate-major, ``leaf`` lanes; the last block's unused lanes are zeros
    whose distances are never read), so a leaf's distances are computed across the block."""

    def __init__(self, Z: np.ndarray, leaf: int = TREE_LEAF) -> None:
        n, d = Z.shape
        c = Z.mean(axis=0)
        V = np.eye(d)
        if n > d:
            w, U = np.linalg.eigh(np.cov((Z - c).T))
            if np.isfinite(w).all():
                V = np.ascontiguousarray(U[:, ::-1])
        Zr = np.ascontiguousarray((Z - c) @ V)
        dp = -(-d // 8) * 8  # boxes padded to whole SIMD registers
        perm, child, start, end, box = _build_tree(Zr, int(leaf), dp)
        nb = -(-n // leaf)
        blocks = np.zeros((nb * leaf, d))
        blocks[:n] = Z[perm]
        blocks = np.ascontiguousarray(blocks.reshape(nb, leaf, d).transpose(0, 2, 1))
        self.c, self.V = c, V
        self.radius = float(np.sqrt((Zr * Zr).sum(axis=1)).max()) if n else 0.0
        # The fields of TreeArrays as a plain tuple: numba unboxes it faster than a named one.
        self.arrays = (blocks, perm, child, start, end, box, c, V, ROT_TOL * (1.0 + self.radius))


@numba.njit(inline="always")
def _before(da: float, ia: int, db: float, ib: int) -> bool:
    return da < db or (da == db and ia < ib)


@numba.njit(inline="always")
def _offer(hd, hi, m, cap, d2, i):
    """Offer (d2, i) to the max-heap (hd, hi) of size m <= cap ordered by (distance, index); new size."""
    if m < cap:
        j = m
        while j > 0:
            p = (j - 1) >> 1
            if _before(d2, i, hd[p], hi[p]):
                break
            hd[j] = hd[p]
            hi[j] = hi[p]
            j = p
        hd[j] = d2
        hi[j] = i
        return m + 1
    if not _before(d2, i, hd[0], hi[0]):
        return m
    _replace_top(hd, hi, m, d2, i)
    return m


@numba.njit(inline="always")
def _replace_top(hd, hi, m, d2, i):
    """Put (d2, i) at the root of the max-heap (hd[:m], hi[:m]) and sift it down."""
    j = 0
    while True:
        ch = 2 * j + 1
        if ch >= m:
            break
        if ch + 1 < m and _before(hd[ch], hi[ch], hd[ch + 1], hi[ch + 1]):
            ch += 1
        if _before(d2, i, hd[ch], hi[ch]):
            hd[j] = hd[ch]
            hi[j] = hi[ch]
            j = ch
        else:
            break
    hd[j] = d2
    hi[j] = i


@numba.njit(inline="always")
def _heapsort(hd, hi, m):
    """Sort the max-heap (hd[:m], hi[:m]) in place into ascending (distance, index) order."""
    for e in range(m - 1, 0, -1):
        d2, i = hd[e], hi[e]
        hd[e], hi[e] = hd[0], hi[0]
        _replace_top(hd, hi, e, d2, i)


RADIX_MIN = 64  # below this many points :func:`_sort_pairs` heapsorts (the radix passes' fixed cost dominates)


@numba.njit(cache=True)
def _sort_pairs(hd, hi, m):
    """Sort the max-heap (hd[:m], hi[:m]) into ascending (distance, index) order.

    Heapsort is bound by the latency of one dependent load per level: 27 us for the 401 of a dense query.
    An LSD radix sort on the bits of the squared distances (non-negative floats sort as their bit patterns),
    one pass per byte that varies, takes 9 us; it is stable, so runs of equal distances are then put in index
    order (rare: duplicates or exact ties)."""
    if m < RADIX_MIN:
        _heapsort(hd, hi, m)
        return
    ka = hd[:m].view(np.uint64)
    ia = hi[:m]
    kb = np.empty(m, dtype=np.uint64)
    ib = np.empty(m, dtype=np.int64)
    cnt = np.zeros((8, 256), dtype=np.int64)
    for j in range(m):
        k = ka[j]
        for p in range(8):
            cnt[p, (k >> np.uint64(8 * p)) & np.uint64(255)] += 1
    src_k, src_i, dst_k, dst_i = ka, ia, kb, ib
    passes = 0
    for p in range(8):
        sh = np.uint64(8 * p)
        if cnt[p, (ka[0] >> sh) & np.uint64(255)] == m:
            continue  # every key has this byte
        tot = 0
        for b in range(256):
            c = cnt[p, b]
            cnt[p, b] = tot
            tot += c
        for j in range(m):
            k = src_k[j]
            b = (k >> sh) & np.uint64(255)
            pos = cnt[p, b]
            cnt[p, b] = pos + 1
            dst_k[pos] = k
            dst_i[pos] = src_i[j]
        src_k, dst_k = dst_k, src_k
        src_i, dst_i = dst_i, src_i
        passes += 1
    if passes % 2 == 1:
        for j in range(m):  # loops, not slice copies or np.sort: their compiled machinery took 5 s of first compile
            ka[j] = src_k[j]
            ia[j] = src_i[j]
    j = 0
    while j < m - 1:
        if hd[j + 1] != hd[j]:
            j += 1
            continue
        e = j + 1
        while e < m and hd[e] == hd[j]:
            e += 1
        for a in range(j + 1, e):  # the run's indices ascending (insertion sort: runs are a few points)
            v = ia[a]
            b = a - 1
            while b >= j and ia[b] > v:
                ia[b + 1] = ia[b]
                b -= 1
            ia[b + 1] = v
        j = e


@numba.njit(inline="always")
def _box_sqdist(box, node, zr) -> float:
    """Squared distance (rotated coordinates; a bound only) of zr to a node's box ``box[node] = (lo, hi)``."""
    h = box.shape[1] // 2
    s = 0.0
    for a in range(h):
        u = box[node, a] - zr[a]
        w = zr[a] - box[node, h + a]
        t = max(u, w)
        if t > 0.0:
            s += t * t
    return s


@numba.njit(inline="always")
def _leaf_sqdist(blocks, b, z, acc, out) -> None:
    """:func:`_sqdist1` of the ``leaf`` lanes of block b to z into out, the same operations in the same order
    per lane (so the same floats), computed across lanes (acc: scratch, shape (4, leaf))."""
    d = blocks.shape[1]
    L = blocks.shape[2]
    for q in range(L):
        acc[0, q] = 0.0
        acc[1, q] = 0.0
        acc[2, q] = 0.0
        acc[3, q] = 0.0
    i = 0
    while i + 4 <= d:
        for j in range(4):
            zj = z[i + j]
            for q in range(L):
                t = zj - blocks[b, i + j, q]
                acc[j, q] += t * t
        i += 4
    for q in range(L):
        out[q] = acc[0, q] + acc[1, q] + acc[2, q] + acc[3, q]
    while i < d:
        zi = z[i]
        for q in range(L):
            t = zi - blocks[b, i, q]
            out[q] += t * t
        i += 1


@numba.njit(inline="always")
def _push(hb, hn, size, b, node):
    """Push (b, node) onto the min-heap (hb, hn) of size ``size``; new size."""
    j = size
    while j > 0:
        p = (j - 1) >> 1
        if hb[p] <= b:
            break
        hb[j] = hb[p]
        hn[j] = hn[p]
        j = p
    hb[j] = b
    hn[j] = node
    return size + 1


@numba.njit(inline="always")
def _pop(hb, hn, size):
    """Remove the root of the min-heap (hb, hn); new size."""
    size -= 1
    b = hb[size]
    node = hn[size]
    j = 0
    while True:
        ch = 2 * j + 1
        if ch >= size:
            break
        if ch + 1 < size and hb[ch + 1] < hb[ch]:
            ch += 1
        if hb[ch] < b:
            hb[j] = hb[ch]
            hn[j] = hn[ch]
            j = ch
        else:
            break
    hb[j] = b
    hn[j] = node
    return size


@numba.njit(inline="always")
def _limit(thr: float, delta: float) -> float:
    """Squared box distance beyond which a node holds no point within squared distance thr."""
    if thr == math.inf:
        return math.inf
    r = math.sqrt(thr) + delta
    return r * r * (1.0 + 1e-12)


class TreeArrays(NamedTuple):
    """The arrays of a :class:`RotatedTree` (:attr:`RotatedTree.arrays`, passed to numba as a plain tuple in
    this order): leaf blocks (nb, d, leaf), point order, left child (-1: leaf), node ranges start:end,
    rotated boxes (nodes, 2 dp), centre c (d,), axes V (d, d), rounding bound tol."""

    blocks: np.ndarray
    perm: np.ndarray
    child: np.ndarray
    start: np.ndarray
    end: np.ndarray
    box: np.ndarray
    c: np.ndarray
    V: np.ndarray
    tol: float


class Point(NamedTuple):
    """A query of :func:`_knn`: z in the scaled coordinates, zr rotated, delta the pruning bound's widening."""

    z: np.ndarray
    zr: np.ndarray
    delta: float


class Scratch(NamedTuple):
    """Work buffers of :func:`_knn`: the answer max-heap (hd, hi), the node min-heap (hb, hn), a leaf's
    partial sums and distances (acc, dist), the side buffer of a guessed search (sd, si)."""

    hd: np.ndarray
    hi: np.ndarray
    hb: np.ndarray
    hn: np.ndarray
    acc: np.ndarray
    dist: np.ndarray
    sd: np.ndarray
    si: np.ndarray


@numba.njit(cache=True)
def _knn(t: TreeArrays, q: Point, K, thr, thr2, w: Scratch):
    """The K first points in (distance, index) order among those with squared distance below thr2 (or equal
    to the K-th once K are found) into the max-heap (hd, hi); returns how many were found (<= K), -1 when
    the side buffer (sd, si) overflowed. Best first: the node heap (hb, hn) yields nodes by box distance;
    each is followed down to a leaf, the farther children queued; the search ends when the nearest queued box
    is beyond the current K-th distance. While fewer than K are found the search first filters by the
    smaller thr (a guess); points between thr and thr2 wait in the side buffer and nodes within thr2 stay
    queued, so that when the guess holds fewer than K points the search resumes at thr2 where it stopped."""
    blocks, perm, child, start, end, box = t.blocks, t.perm, t.child, t.start, t.end, t.box
    z, zr, delta = q.z, q.zr, q.delta
    hd, hi, hb, hn, acc, dist, sd, si = w.hd, w.hi, w.hb, w.hn, w.acc, w.dist, w.sd, w.si
    m = 0
    lim = _limit(thr, delta)
    side = thr2 > thr
    plim = _limit(thr2, delta) if side else lim
    ns = 0
    L = blocks.shape[2]
    cand = np.empty(L, dtype=np.int64)
    b0 = _box_sqdist(box, 0, zr)
    if b0 > plim:
        return 0
    size = _push(hb, hn, 0, b0, 0)
    while True:
        while size > 0:
            if hb[0] > lim:
                break
            node = hn[0]
            size = _pop(hb, hn, size)
            ch = child[node]
            while ch >= 0:
                bl = _box_sqdist(box, ch, zr)
                br = _box_sqdist(box, ch + 1, zr)
                if bl <= br:
                    node, bn, other, bo = ch, bl, ch + 1, br
                else:
                    node, bn, other, bo = ch + 1, br, ch, bl
                if bo <= plim:
                    size = _push(hb, hn, size, bo, other)
                if bn > lim:
                    if bn <= plim:
                        size = _push(hb, hn, size, bn, node)
                    node = -1
                    break
                ch = child[node]
            if node < 0:
                continue
            s0 = start[node]
            _leaf_sqdist(blocks, s0 // L, z, acc, dist)
            bound = thr2 if side else thr  # compact the lanes that may qualify, without branches (6 % faster)
            nc = 0
            for q in range(end[node] - s0):
                cand[nc] = q
                nc += np.int64(dist[q] <= bound)
            for p in range(nc):
                q = cand[p]
                d2 = dist[q]
                if d2 < thr or (d2 == thr and m == K):
                    m = _offer(hd, hi, m, K, d2, perm[s0 + q])
                    if m == K:
                        if hd[0] < thr:
                            thr = hd[0]
                            lim = _limit(thr, delta)
                        if side:
                            side = False
                            plim = lim
                elif side and d2 < thr2:
                    if ns == sd.shape[0]:
                        return -1
                    sd[ns] = d2
                    si[ns] = perm[s0 + q]
                    ns += 1
        if not side:
            return m
        side = False
        for j in range(ns):
            m = _offer(hd, hi, m, K, sd[j], si[j])
        thr = hd[0] if m == K else thr2
        lim = _limit(thr, delta)
        plim = lim


@numba.njit(inline="always")
def scaled_point(x, lo, hi, slo, scale):
    """One query point of a streaming estimate: z = (x - slo) * scale (d,), whether x lies outside
    [lo, hi] (extrapolating), and whether every z is finite."""
    d = x.shape[0]
    extrapolating = False
    finite = True
    z = np.empty(d)
    for i in range(d):
        if x[i] < lo[i] or x[i] > hi[i]:
            extrapolating = True
        z[i] = (x[i] - slo[i]) * scale[i]
        if not math.isfinite(z[i]):
            finite = False
    return z, extrapolating, finite


@numba.njit(cache=True)
def _tree_query(tree, z, mode, k_a, k_max, guess):
    """Section 3.6.2 (``mode`` 0, k_a = k_min) or the k_a nearest (1) by :func:`_knn` in ``tree``
    (:attr:`RotatedTree.arrays`, the fields of :class:`TreeArrays`): (indices in
    (distance, index) order, their squared distances, ellipsoid count capped at k_max + 1, squared distance
    of the (k_max + 1)-th point when more than k_max are inside, else -1). ``guess``: a squared radius to try
    first for the (k_max + 1)-th point (one that holds fewer points resumes the search at the unit ball,
    :func:`_knn`), ``inf`` to search the k_a nearest first (fewer than k_a inside expected), < 0 none; any
    value gives the same answer."""
    t = TreeArrays(tree[0], tree[1], tree[2], tree[3], tree[4], tree[5], tree[6], tree[7], tree[8])
    blocks, perm, child, box, c, V = t.blocks, t.perm, t.child, t.box, t.c, t.V
    d = blocks.shape[1]
    zr = np.zeros(max(d, box.shape[1] // 2))
    nz = 0.0
    for a in range(d):
        s = 0.0
        for b in range(d):
            s += (z[b] - c[b]) * V[b, a]
        zr[a] = s
        nz += s * s
    q = Point(z, zr, t.tol + ROT_TOL * math.sqrt(nz))
    n = perm.shape[0]
    k_a = min(k_a, n)
    K = max(k_max + 1, k_a) if mode == 1 else k_max + 1
    hd = np.empty(max(K, k_a))
    hi = np.empty(max(K, k_a), dtype=np.int64)
    L = blocks.shape[2]
    w = Scratch(hd, hi, np.empty(child.shape[0]), np.empty(child.shape[0], dtype=np.int64), np.empty((4, L)),
                np.empty(L), np.empty(SIDE), np.empty(SIDE, dtype=np.int64))
    if guess == math.inf:
        k = _knn(t, q, k_a, math.inf, math.inf, w)
        if k == k_a and hd[0] >= UPPER2:
            n_in = 0
            for j in range(k):
                if hd[j] < UPPER2:
                    n_in += 1
            _sort_pairs(hd, hi, k)
            return hi[:k].copy(), hd[:k].copy(), n_in, -1.0
    m = -1
    if 0.0 <= guess < UPPER2:
        m = _knn(t, q, K, guess, UPPER2, w)
    if m < 0:
        m = _knn(t, q, K, UPPER2, UPPER2, w)
    n_ell = min(m, k_max + 1)
    if m < k_a:
        k = _knn(t, q, k_a, math.inf, math.inf, w)
    elif mode == 1:
        k = k_a
    else:
        k = min(m, k_max)
    _sort_pairs(hd, hi, m if m >= k_a else k)
    dcap2 = hd[k_max] if m > k_max else -1.0
    return hi[:k].copy(), hd[:k].copy(), n_ell, dcap2


def kth_nearest_sqdist(tree: RotatedTree, Z: np.ndarray, k: int) -> np.ndarray:
    """Squared distance (shape (m,)) from each point of Z (shape (m, d), the tree's coordinates) to its k-th
    nearest point of ``tree`` (the tree's last point when it holds fewer): the same floats as cKDTree's k
    nearest (:func:`sqdist`), found by the best-first search, which stays fast for queries far from every point
    (healing admission: 0.75 s for 81 000 manifold rows against cKDTree's 12 s)."""
    Z = np.ascontiguousarray(Z, dtype=float)
    out = np.empty(len(Z))
    arrays = tree.arrays
    k = int(k)
    for j in range(len(Z)):
        out[j] = _tree_query(arrays, Z[j], MODE_NEIGHBOURS, k, k - 1, math.inf)[1][-1]
    return out


ROTATED_CACHE = 4  # trees kept per process: one store's feature sets (vx, vy, the density space), ~15 MB each
_ROTATED: OrderedDict[tuple, RotatedTree] = OrderedDict()


def rotated_tree(Z: np.ndarray) -> RotatedTree:
    """The :class:`RotatedTree` of the scaled points Z (shape (n, d)), from a small per-process cache keyed by
    Z's bytes: the tree is a pure function of Z, and the estimators of one store (NW, GPR, the fused filter's
    kernel, the vy estimator's vx speed estimator) scale it alike, so a compare builds each tree once instead of
    once per estimator (measured in the demo: 48 s of tree builds)."""
    Z = np.ascontiguousarray(Z, dtype=float)
    key = (Z.shape, hashlib.blake2b(Z.view(np.uint8).reshape(-1), digest_size=20).digest())
    tree = _ROTATED.get(key)
    if tree is None:
        tree = RotatedTree(Z)
        _ROTATED[key] = tree
        while len(_ROTATED) > ROTATED_CACHE:
            _ROTATED.popitem(last=False)
    else:
        _ROTATED.move_to_end(key)
    return tree


def clear_tree_cache() -> None:
    """Forget the trees :func:`rotated_tree` keeps (a process that moves on to another store)."""
    _ROTATED.clear()


class EllipsoidSelector:
    """The rotated tree over reference points X (shape (n, d), raw units, finite) in the scaled coordinates
    z = (X - min) / (span r); scipy's tree answers :meth:`count` (``exact_count``) only."""

    def __init__(self, X: np.ndarray, lo: np.ndarray, hi: np.ndarray, r: np.ndarray) -> None:
        X = np.asarray(X, dtype=float)
        self.lo = np.asarray(lo, dtype=float)
        self.scale = 1.0 / (span(lo, hi) * np.asarray(r, dtype=float))
        self.Z = np.ascontiguousarray((X - self.lo) * self.scale)
        if X.ndim != 2 or not len(X):
            raise ValueError(f"selection: need reference points of shape (n >= 1, d), got {X.shape}")
        if not np.isfinite(self.Z).all():
            raise ValueError("selection: the reference points and their scaling must be finite")
        self.n = len(X)
        self.tree = cKDTree(self.Z, leafsize=32)
        self._rotated: RotatedTree | None = None

    def scaled(self, x: np.ndarray) -> np.ndarray:
        """Scaled coordinates of raw feature vectors x (shape (..., d))."""
        return (np.asarray(x, dtype=float) - self.lo) * self.scale

    def count(self, z: np.ndarray) -> int:
        """Number of reference points inside the unit ellipsoid around z."""
        return int(self.tree.query_ball_point(z, 1.0, return_length=True))

    def exhaustive(self, z: np.ndarray, mode: int, k: int, k_max: int) -> tuple[np.ndarray, np.ndarray, int]:
        """The defining answer by exhaustive search: distances, indices in (distance, index) order, capped count."""
        d2 = np.empty(self.n)
        sqdist(self.Z, np.ascontiguousarray(z, dtype=float), d2)
        idx, d2, n_ell, _, _ = _choose(d2, np.arange(self.n, dtype=np.int64), math.inf, mode, min(k, self.n),
                                       k_max)
        return np.sqrt(d2), idx, n_ell

    def rotated(self) -> RotatedTree:
        """The :class:`RotatedTree` of the queries (built once, on demand; shared through :func:`rotated_tree`
        by every selector of the process over the same scaled points)."""
        if self._rotated is None:
            self._rotated = rotated_tree(self.Z)
        return self._rotated

    def query(self, z: np.ndarray, mode: int, k: int, k_max: int, exact_count: bool = False,
              guess: float = NO_GUESS) -> tuple[np.ndarray, np.ndarray, int, float]:
        """:meth:`select` (``mode`` MODE_SELECT, k = k_min) or :meth:`neighbours` (MODE_NEIGHBOURS), and the
        squared distance of the (k_max + 1)-th point when more than k_max are inside (else -1). ``guess``: a
        squared radius to try first for that point (speed only). A non-finite z, or one of the wrong shape,
        raises ValueError."""
        z = np.ascontiguousarray(z, dtype=float)
        if z.shape != (self.Z.shape[1],):
            raise ValueError(f"selection: the query point must have shape ({self.Z.shape[1]},), got {z.shape}")
        if not np.isfinite(z).all():
            raise ValueError("selection: the query point must be finite")
        i, d2, n_ell, dcap2 = _tree_query(self.rotated().arrays, z, mode, k, k_max, guess)
        if exact_count and n_ell > k_max:
            n_ell = self.count(z)
        return np.sqrt(d2), i, n_ell, dcap2

    def select(self, z: np.ndarray, k_min: int, k_max: int, exact_count: bool = False
               ) -> tuple[np.ndarray, np.ndarray, int]:
        """Section 3.6.2: distances, indices (ascending) of the points used, and the count inside the ellipsoid."""
        return self.query(z, MODE_SELECT, k_min, k_max, exact_count)[:3]

    def neighbours(self, z: np.ndarray, k: int, k_max: int, exact_count: bool = False
                   ) -> tuple[np.ndarray, np.ndarray, int]:
        """The k nearest (GPR) and the ellipsoid count, capped at k_max + 1 as in :meth:`select`."""
        return self.query(z, MODE_NEIGHBOURS, k, k_max, exact_count)[:3]


class StreamSelector:
    """Streaming front of an :class:`EllipsoidSelector` (the same answers, to the last bit): each query first
    tries ``TREE_GUESS`` times the previous query's (k_max + 1)-th distance (or the k nearest first when the
    previous ellipsoid held fewer than k). Counters: ``queries`` answered, ``searches`` tree searches."""

    def __init__(self, selector: EllipsoidSelector) -> None:
        self.selector = selector
        self.queries = self.searches = 0
        self.reset()

    def reset(self) -> None:
        """Forget the previous query (the next one searches without a warm start)."""
        self._short = False  # previous query: fewer than k inside the ellipsoid
        self._cap2 = -1.0  # previous squared (k_max + 1)-th distance when more than k_max were inside, else -1

    def next_guess(self) -> float:
        """The ``guess`` of the next :func:`_tree_query` (speed only)."""
        return (TREE_GUESS * TREE_GUESS * self._cap2 if self._cap2 > 0.0
                else math.inf if self._short else NO_GUESS)

    def record(self, n_ell: int, dcap2: float, k: int) -> None:
        """Remember a tree answer (count, squared (k_max + 1)-th distance or -1) for the next guess; ``k``: k_min
        or the neighbour count asked for (counts a search; callers outside :meth:`select`/:meth:`neighbours`
        count ``queries`` themselves)."""
        self._cap2 = dcap2
        self._short = n_ell < k
        self.searches += 1

    def _query(self, z: np.ndarray, mode: int, k: int, k_max: int, exact_count: bool):
        self.queries += 1
        d, i, n_ell, dcap2 = self.selector.query(z, mode, k, k_max, exact_count, self.next_guess())
        self.record(n_ell, dcap2, k)
        return d, i, n_ell

    def select(self, z: np.ndarray, k_min: int, k_max: int, exact_count: bool = False
               ) -> tuple[np.ndarray, np.ndarray, int]:
        """As :meth:`EllipsoidSelector.select`."""
        return self._query(z, MODE_SELECT, k_min, k_max, exact_count)

    def neighbours(self, z: np.ndarray, k: int, k_max: int, exact_count: bool = False
                   ) -> tuple[np.ndarray, np.ndarray, int]:
        """As :meth:`EllipsoidSelector.neighbours`."""
        return self._query(z, MODE_NEIGHBOURS, k, k_max, exact_count)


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


load_without_refresh(*list(globals().values()))  # cached builds load without numba's registries

__all__ = [
    "RADIUS_RULES",
    "EllipsoidSelector",
    "SelectionSettings",
    "StreamSelector",
    "auto_r0",
    "clear_tree_cache",
    "kth_nearest_sqdist",
    "rotated_tree",
    "radii",
    "select_brute_force",
    "sqdist",
]
