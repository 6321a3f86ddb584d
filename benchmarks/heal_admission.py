"""Sparse admission of generated rows on development logs (``benchmarks/results/heal_admission.md``).

``python -m benchmarks.heal_admission --base STORE --dev DIR --add NAME=FOLDER [--add ...]``: for each addition
folder (a regen or sweep output), the reduced additions are admitted with rule ``all`` and sparse quantiles
0.3-0.9, capped as ``heal`` does, and NW and GPR vy RMSE of every noisy development log (``tools/dev_logs.py``)
is printed per store. The figures choose the default, so they must never come from the logs the README scores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from velheal.estimator import KernelEstimator, ReferenceStore, evaluate
from velheal.healing.admission import AdmissionSettings, admit
from velheal.healing.reduction import ReductionSettings
from velheal.healing.reference import MAX_ADDED_SHARE, addition_rows, cap_additions, reduce_rows
from velheal.models.logio import read_log
from velheal.pipelines.estimate import run_estimation


def score(store: ReferenceStore, logs, methods=("nw", "gpr")) -> dict:
    out = {}
    for m in methods:
        est = KernelEstimator("vy", m).fit(store)
        for t in logs:
            out[(m, t.name)] = evaluate(t.frame["vy"], run_estimation(t, "vy", m, est).frame)["rmse"]
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True)
    ap.add_argument("--dev", type=Path, required=True, help="folder of development logs (tools/dev_logs.py)")
    ap.add_argument("--add", action="append", required=True, metavar="NAME=FOLDER")
    args = ap.parse_args(argv)
    base = ReferenceStore.load(args.base)
    logs = [read_log(p) for p in sorted(args.dev.glob("*_noisy.parquet"))]
    print("base", {k: round(v, 3) for k, v in score(base, logs).items()}, flush=True)
    for item in args.add:
        name, folder = item.split("=", 1)
        rows, _ = addition_rows([Path(folder)])
        reduced = reduce_rows(rows, ReductionSettings())
        for q in ("all", 0.3, 0.5, 0.7, 0.9):
            s = AdmissionSettings(rule="all") if q == "all" else AdmissionSettings(quantile=q)
            verdict = admit(base, reduced, s)
            kept = cap_additions(reduced[verdict.admitted].reset_index(drop=True), len(base.table),
                                 MAX_ADDED_SHARE, 0)
            store = ReferenceStore.from_rows(pd.concat([base.table, kept], ignore_index=True))
            print(f"{name} q={q} admitted={verdict.n_admitted} kept={len(kept)}",
                  {k: round(v, 3) for k, v in score(store, logs).items()}, flush=True)


if __name__ == "__main__":
    main()
