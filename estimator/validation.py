"""Cross-validation that leaves whole tests (or vehicles) out, for bandwidths and other settings."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from .core import KernelEstimator
from .store import ReferenceStore


def cross_validate(store: ReferenceStore, target: str = "vy", method: str = "nw", config: str = "default",
                   grid: Mapping[str, Sequence] | None = None, *, group: str = "test", n_folds: int = 5,
                   max_rows_per_fold: int = 2000, seed: int = 0) -> pd.DataFrame:
    """Grouped K-fold CV on the store's own rows (teacher-forced: their stored features, incl. the true previous
    target): the rows of whole groups (tests by default) are held out and estimated from the others.

    ``grid`` maps KernelEstimator overrides to candidate values (default: NW ``bandwidth_factor``). Returns one
    row per setting combination: the settings, ``rmse`` over all held-out rows and ``rmse_fold_std``.
    """
    grid = dict(grid or {"bandwidth_factor": (0.25, 0.5, 1.0, 2.0, 4.0)})
    names = store.table[group].to_numpy()
    unique = pd.unique(names)
    if len(unique) < 2:
        raise ValueError(f"cross_validate: need at least 2 distinct {group!r} values")
    rng = np.random.default_rng(seed)
    folds = np.array_split(rng.permutation(unique), min(n_folds, len(unique)))
    combos = [dict(zip(grid, values)) for values in itertools.product(*grid.values())]
    sq = np.zeros((len(combos), len(folds)))
    counts = np.zeros(len(folds))
    for fi, held in enumerate(folds):
        test_mask = np.isin(names, held)
        train = ReferenceStore.from_rows(store.table[~test_mask], list(store.feature_sets.values()),
                                         variants=_variants(combos, target, method, config))
        test_idx = np.flatnonzero(test_mask)
        if len(test_idx) > max_rows_per_fold:
            test_idx = np.sort(rng.choice(test_idx, max_rows_per_fold, replace=False))
        truth = store.y(target)[test_idx]
        counts[fi] = len(test_idx)
        for ci, combo in enumerate(combos):
            est = KernelEstimator(target, method, config, **combo).fit(train)
            X = store.X(est.feature_set)[test_idx]
            err = est.estimate_features(X)["estimate"].to_numpy() - truth
            sq[ci, fi] = float(err @ err)
    rows = []
    for ci, combo in enumerate(combos):
        fold_rmse = np.sqrt(sq[ci] / counts)
        rows.append({**combo, "rmse": math.sqrt(sq[ci].sum() / counts.sum()), "rmse_fold_std": float(fold_rmse.std())})
    return pd.DataFrame(rows).sort_values("rmse", ignore_index=True)


def _variants(combos, target, method, config) -> tuple[str, ...]:
    return tuple({KernelEstimator(target, method, config, **c).selection.importance for c in combos})


__all__ = ["cross_validate"]
