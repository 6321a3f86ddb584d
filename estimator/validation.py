"""Cross-validation that leaves whole tests (or vehicles) out, for bandwidths and other settings."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from .core import KernelEstimator
from .features import VehicleConstants
from .metrics import evaluate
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


def leave_one_group_out(logs: Sequence[tuple[str, pd.DataFrame, VehicleConstants]], estimators: Mapping[str, Mapping],
                        *, target: str = "vy", group_of=lambda name, vehicle: vehicle.name,
                        feature_sets: Sequence[str] | None = None) -> pd.DataFrame:
    """Honest (recursive) evaluation: for each group (vehicle by default) a store is built from the other groups'
    logs and every log of the group is estimated. ``estimators`` maps a label to KernelEstimator keyword
    arguments (target, method, config, overrides). One row per (group, log, label) with :func:`evaluate` figures."""
    groups = [group_of(name, v) for name, _, v in logs]
    rows = []
    for g in dict.fromkeys(groups):
        ref = [(n, df, v) for (n, df, v), gg in zip(logs, groups) if gg != g]
        kwargs = {} if feature_sets is None else {"feature_sets": feature_sets}
        store = ReferenceStore.build([df for _, df, _ in ref], [v for _, _, v in ref], tests=[n for n, _, _ in ref],
                                     **kwargs)
        fitted = {label: KernelEstimator(**{"target": target, **kw}).fit(store) for label, kw in estimators.items()}
        for (name, df, v), gg in zip(logs, groups):
            if gg != g:
                continue
            for label, est in fitted.items():
                rows.append({"group": g, "log": name, "estimator": label,
                             **evaluate(df[target], est.predict(df, v))})
    return pd.DataFrame(rows)


__all__ = ["cross_validate", "leave_one_group_out"]
