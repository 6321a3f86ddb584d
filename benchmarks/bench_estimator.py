"""Per-estimate cost of the streaming estimators, lateral (kinematic_vy) feature set, on the base store.

The store is the shipped default (``velheal build-reference``, the demo's first step: 113 892 rows), read from
``--store`` or built into a temporary folder first (about 100 s); the samples are the first 400 of the shipped
noisy double lane change (``lat1_dlc_85kph_dry_noisy``, never in a store). ``--synthetic`` measures on the
earlier 40 000-row synthetic store and its lane change instead (the history in results/bench_estimator.md).

Each figure is set against a naive implementation run here on the same store and samples: scipy cKDTree
neighbours with numpy Nadaraya–Watson, and scikit-learn's GaussianProcessRegressor fitted per point.
Run: .venv/bin/python -m benchmarks.bench_estimator [--store PATH | --synthetic]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from velheal.estimator import KernelEstimator, ReferenceStore, compute_features
from tools.synthetic import THESIS_VEHICLES, maneuver_library

STORE_ROWS = 40_000
SEED = 0


def build_store() -> tuple[ReferenceStore, pd.DataFrame, object]:
    frames, vehicles, names = [], [], []
    for i, v in enumerate(THESIS_VEHICLES.values()):
        for name, df in maneuver_library(v, noise=1.0, seed=i, speeds_mps=(10.0, 20.0, 30.0), duration_s=6.0):
            frames.append(df)
            vehicles.append(v)
            names.append(name)
    rows = pd.concat([ReferenceStore.rows_of(df, v, test=n) for df, v, n in zip(frames, vehicles, names)],
                     ignore_index=True)
    keep = np.sort(np.random.default_rng(SEED).choice(len(rows), STORE_ROWS, replace=False))
    store = ReferenceStore.from_rows(rows.iloc[keep], rows_before=len(rows), variants=("pearson", "pearson_abs"))
    v = THESIS_VEHICLES["C-class"]
    test = maneuver_library(v, kinds=("lane_change",), speeds_mps=(18.0,), amplitudes_rad=(1.2,), noise=1.0,
                            seed=99, duration_s=10.0)[0][1]
    return store, test, v


def base_store(path: str | None, tmp: Path) -> tuple[ReferenceStore, pd.DataFrame, object]:
    """The base store (read from ``path`` or built into ``tmp``) and the held-out noisy double lane change."""
    from velheal.healing.constants import vehicle_constants
    from velheal.healing.reference import build_reference
    from velheal.models.logio import data_root, read_log

    if path is None:
        path = tmp / "base"
        build_reference(path, workers=2, progress=False)
    test = read_log(data_root() / "logs" / "lat1_dlc_85kph_dry_noisy.parquet")
    return ReferenceStore.load(path), test.frame, vehicle_constants(test.vehicle)


REPEATS = 9  # every timing is the best of this many passes over the same samples (as timeit), ours and naive


def step_pass(est: KernelEstimator, df: pd.DataFrame, vehicle, n: int):
    """A function timing one pass of ``step`` over the first n samples of a fresh stream (ms per estimate)."""
    rows = df.iloc[:n].to_dict("records")
    stream = est.stream(vehicle)
    for row in rows[:5]:
        stream.step(row)  # numba compilation and caches

    def one() -> float:
        stream = est.stream(vehicle)
        started = time.perf_counter()
        for row in rows:
            stream.step(row)
        return 1e3 * (time.perf_counter() - started) / len(rows)
    return one


def paired(ours, naive) -> tuple[float, float]:
    """Best of :data:`REPEATS` passes of each, alternated so that both see the same phases of a shared host
    (its speed drifts by up to 2x over seconds; the ratio is the figure that carries over)."""
    a, b = [], []
    for _ in range(REPEATS):
        a.append(ours())
        b.append(naive())
    return min(a), min(b)


def naive_queries(est: KernelEstimator, df: pd.DataFrame, vehicle) -> np.ndarray:
    X = compute_features(df, vehicle, est.feature_set, u=df["vx"]).to_numpy()
    return est.selector_.scaled(X)


def naive_nw_ms(est: KernelEstimator, Zq: np.ndarray) -> float:
    tree = cKDTree(est.selector_.Z)
    y = est.y_
    started = time.perf_counter()
    for z in Zq:
        d, i = tree.query(z, 400)
        h = np.median(d)
        w = np.exp(-0.5 * (d / h) ** 2)
        float(w @ y[i] / w.sum())
    return 1e3 * (time.perf_counter() - started) / len(Zq)


def naive_gpr_ms(est: KernelEstimator, Zq: np.ndarray, optimise: bool) -> float:
    tree = cKDTree(est.selector_.Z)
    Z, y = est.selector_.Z, est.y_
    kernel = ConstantKernel() * RBF() + WhiteKernel()
    started = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for z in Zq:
            _, i = tree.query(z, 30)
            gp = GaussianProcessRegressor(kernel, normalize_y=True, optimizer="fmin_l_bfgs_b" if optimise else None)
            gp.fit(Z[i], y[i]).predict(z[None], return_std=True)
    return 1e3 * (time.perf_counter() - started) / len(Zq)


def load_seconds(store: ReferenceStore) -> float:
    big = pd.concat([store.table] * 8, ignore_index=True).iloc[:300_000]
    with tempfile.TemporaryDirectory() as tmp:
        path = ReferenceStore.from_rows(big, list(store.feature_sets.values()), variants=("pearson",)).write(
            Path(tmp) / "big")
        started = time.perf_counter()
        ReferenceStore.load(path)
        return time.perf_counter() - started


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", help="the base store's folder (default: build it into a temporary folder)")
    ap.add_argument("--synthetic", action="store_true", help="the earlier 40 000-row synthetic store instead")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        run(args, Path(tmp))


def run(args: argparse.Namespace, tmp: Path) -> None:
    t0 = time.perf_counter()
    store, test, vehicle = build_store() if args.synthetic else base_store(args.store, tmp)
    print(f"store: {len(store)} rows (from {store.manifest['rows_before_reduction']}), built in "
          f"{time.perf_counter() - t0:.1f} s; test log {len(test)} samples")
    nw = KernelEstimator("vy", "nw", speed="log").fit(store)
    nw_chain = KernelEstimator("vy", "nw").fit(store)
    gpr_fast = KernelEstimator("vy", "gpr", speed="log", hyperparameters="fast").fit(store)
    gpr_full = KernelEstimator("vy", "gpr", speed="log").fit(store)
    Zq = naive_queries(nw, test, vehicle)
    nw_naive = lambda: naive_nw_ms(nw, Zq)
    rows = [
        ("NW streaming (u from log)", *paired(step_pass(nw, test, vehicle, 400), nw_naive), 0.03),
        ("NW streaming (u from NW vx estimator)",
         *paired(step_pass(nw_chain, test, vehicle, 400), lambda: 2 * nw_naive()), None),
        ("GPR fast (hyperparameters per store)",
         *paired(step_pass(gpr_fast, test, vehicle, 400), lambda: naive_gpr_ms(gpr_fast, Zq[:100], optimise=False)),
         0.1),
        ("GPR hyperparameters per estimate",
         *paired(step_pass(gpr_full, test, vehicle, 200), lambda: naive_gpr_ms(gpr_full, Zq[:60], optimise=True)),
         0.5),
    ]
    print(f"\n{'estimator':42s} {'ms/estimate':>11s} {'naive ms':>9s} {'speed-up':>8s} {'target ms':>9s}")
    for name, ms, naive, target in rows:
        print(f"{name:42s} {ms:11.3f} {naive:9.3f} {naive / ms:8.1f} {'' if target is None else target:>9}")
    print(f"\nload of a 300 000-row store: {load_seconds(store):.2f} s (target < 2 s)")


if __name__ == "__main__":
    main()
