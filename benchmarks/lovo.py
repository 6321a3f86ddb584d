"""Leave-one-vehicle-out study of the lateral estimators (issue 3, acceptance 2).

The base maneuver library (``healing.library``: six Table 6.1 vehicles x 3 frictions, ~450 runs) is simulated
once. For every vehicle V the reference store is the K-means reduction of the rows of the OTHER five vehicles;
the test logs are V's normal maneuvers (lane changes, sine steer, slalom, step steer at the moderate level on
dry and wet roads), clean and with the default sensor noise. Estimation is honest-recursive (the previous-v_y
feature is the estimator's own output, u from the longitudinal NW estimator fitted on the same store).

Configurations: NW ``default`` and NW ``thesis`` (as published), GPR ``default`` (per-estimate hyperparameters,
honest intervals) with its 95 % interval coverage; ``--variants`` adds NW default with single settings changed.

Run: ``.venv/bin/python -m benchmarks.lovo [--workers 2] [--cache DIR] [--variants]``; writes
``benchmarks/results/lovo.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import pandas as pd

from velheal.estimator import KernelEstimator, ReferenceStore, evaluate
from velheal.healing.executor import process_pool
from velheal.healing.library import LibrarySpec, library_runs
from velheal.healing.reduction import ReductionSettings
from velheal.healing.constants import vehicle_constants
from velheal.healing.reference import reduce_rows, rows_of_frame
from velheal.models.logio import load_vehicle
from velheal.models.sensors import SensorNoise, apply_sensor_noise
from velheal.sim.simulator import simulate

BATCH = 8
RESULTS = Path(__file__).resolve().parent / "results"
# V's test logs: normal maneuvers at the moderate level (35 % of mu g), dry and wet.
TEST_MANEUVERS = ("dlc50_l35", "dlc90_l35", "slc65_l35", "sine60_l35", "slalom45_l35", "step100_l35")
TEST_FRICTIONS = (0.9, 0.6)
NW_CONFIGS = {"nw_default": {}, "nw_thesis": {"config": "thesis"}}
VARIANTS = {  # NW default with one setting changed (investigation, --variants)
    "r0=0.015": {"r0": 0.015},
    "imp=pearson": {"importance": "pearson"},
    "imp=spearman_abs": {"importance": "spearman_abs"},
    "rule=inverse": {"radius_rule": "inverse"},
    "rule=uniform": {"radius_rule": "uniform"},
    "bw=0.5": {"bandwidth_factor": 0.5},
    "bw=2": {"bandwidth_factor": 2.0},
    "auto_count=50": {"auto_count": 50},
    "auto_count=200": {"auto_count": 200},
}


# --- simulation ---------------------------------------------------------------------------------------------

def _simulate_batch(idx: list[int]) -> list[tuple[int, pd.DataFrame]]:
    runs = library_runs(LibrarySpec())
    out = []
    for i, res in zip(idx, simulate([runs[i] for i in idx])):
        if not res.failed and len(res.frame) >= 8:
            out.append((i, res.frame))
    return out


def simulate_library(workers: int, cache: Path | None) -> pd.DataFrame:
    """Frames of every base-library run, concatenated, with column ``run`` (index into ``library_runs``)."""
    if cache is not None and (cache / "library.parquet").exists():
        return pd.read_parquet(cache / "library.parquet")
    n = len(library_runs(LibrarySpec()))
    batches = [list(range(i, min(i + BATCH, n))) for i in range(0, n, BATCH)]
    if workers > 1:
        with process_pool(workers) as pool:
            chunks = list(pool.map(_simulate_batch, batches))
    else:
        chunks = [_simulate_batch(b) for b in batches]
    frames = [f.assign(run=i) for chunk in chunks for i, f in chunk]
    lib = pd.concat(frames, ignore_index=True)
    lib = lib[[c for c in lib.columns if c != "stop_reason"]]
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        lib.to_parquet(cache / "library.parquet")
    return lib


# --- one held-out vehicle -----------------------------------------------------------------------------------

def _vehicle_key(run_name: str) -> str:
    return run_name.split("_mu")[0]


def _job(args) -> dict:
    key, store_rows, rows_before, tests, variants = args
    t0 = time.perf_counter()
    store = ReferenceStore.from_rows(store_rows, rows_before=rows_before)
    vehicle = vehicle_constants(load_vehicle(key))
    configs = {name: dict(kw) for name, kw in NW_CONFIGS.items()}
    if variants:
        configs.update({f"nw_default[{n}]": dict(kw) for n, kw in VARIANTS.items()})
    out = {"vehicle": key, "store_rows": len(store), "logs": [], "seconds": 0.0}
    estimators = {}
    for name, kw in configs.items():
        kw = dict(kw)
        config = kw.pop("config", "default")
        estimators[name] = KernelEstimator("vy", "nw", config, **kw).fit(store)
    estimators["gpr_default"] = KernelEstimator("vy", "gpr", "default").fit(store)
    for test_name, noisy, frame in tests:
        rec = {"test": test_name, "noisy": noisy, "n": len(frame)}
        for name, est in estimators.items():
            res = evaluate(frame["vy"].to_numpy(), est.predict(frame, vehicle))
            rec[name] = res["rmse"]
            if name == "gpr_default":
                rec["gpr_coverage"] = res["coverage"]
        out["logs"].append(rec)
    out["seconds"] = time.perf_counter() - t0
    out["r0_default"] = estimators["nw_default"].r0_
    return out


def _tests_of(lib: pd.DataFrame, runs, key: str) -> list[tuple[str, bool, pd.DataFrame]]:
    wanted = {f"{key}_mu{mu:g}_{m}" for mu in TEST_FRICTIONS for m in TEST_MANEUVERS}
    out = []
    by_run = dict(tuple(lib.groupby("run", sort=True)))
    for i, run in enumerate(runs):
        if run.name in wanted and i in by_run:
            frame = by_run[i].drop(columns="run").reset_index(drop=True)
            out.append((run.name, False, frame))
            noisy = apply_sensor_noise(frame, SensorNoise(), seed=1000 + i, wheel_radius_m=run.vehicle.wheel_radius_m)
            out.append((run.name, True, noisy))
    return out


# --- report -------------------------------------------------------------------------------------------------

def _fmt(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x:.3f}"


def report(results: list[dict], sim_s: float, total_s: float) -> str:
    logs = pd.DataFrame([{"vehicle": r["vehicle"], **rec} for r in results for rec in r["logs"]])
    cols = [c for c in logs.columns if c.startswith("nw_") or c == "gpr_default"]
    lines = ["# Leave-one-vehicle-out, lateral velocity (honest recursive mode)", "",
             f"Reference: base library (healing.library, LibrarySpec()) of the five other vehicles, reduced "
             f"(ReductionSettings()); test logs: the held-out vehicle's {', '.join(TEST_MANEUVERS)} at "
             f"mu {', '.join(map(str, TEST_FRICTIONS))} ({len(TEST_MANEUVERS) * len(TEST_FRICTIONS)} logs per "
             f"vehicle), clean and with SensorNoise() defaults. RMSE in m/s over all samples of a log; "
             f"mean / median over the vehicle's logs. GPR: default config, per-estimate hyperparameters, "
             f"honest intervals; coverage = share of samples inside the 95 % interval.", ""]
    for noisy in (False, True):
        sub = logs[logs.noisy == noisy]
        lines += [f"## {'Noisy (SensorNoise defaults)' if noisy else 'Clean'} logs", "",
                  "| held-out vehicle | store rows | NW default mean / median | NW thesis mean / median "
                  "| GPR default mean / median | GPR 95 % coverage | default < thesis |",
                  "|---|---:|---:|---:|---:|---:|:---:|"]
        for r in results:
            g = sub[sub.vehicle == r["vehicle"]]
            d, t, gp = g["nw_default"], g["nw_thesis"], g["gpr_default"]
            lines.append(f"| {r['vehicle']} | {r['store_rows']} | {_fmt(d.mean())} / {_fmt(d.median())} | "
                         f"{_fmt(t.mean())} / {_fmt(t.median())} | {_fmt(gp.mean())} / {_fmt(gp.median())} | "
                         f"{_fmt(g['gpr_coverage'].mean())} | {'yes' if d.mean() < t.mean() else 'NO'} |")
        d, t, gp = sub["nw_default"], sub["nw_thesis"], sub["gpr_default"]
        lines.append(f"| **all** | | **{_fmt(d.mean())}** / {_fmt(d.median())} | **{_fmt(t.mean())}** / "
                     f"{_fmt(t.median())} | {_fmt(gp.mean())} / {_fmt(gp.median())} | "
                     f"{_fmt(sub['gpr_coverage'].mean())} | {'yes' if d.mean() < t.mean() else 'NO'} |")
        lines.append("")
    extra = [c for c in cols if c.startswith("nw_default[")]
    if extra:
        lines += ["## NW default with one setting changed (mean RMSE over all logs and vehicles)", "",
                  "| variant | clean | noisy | worst vehicle (clean) |", "|---|---:|---:|---:|"]
        for c in ["nw_default", *extra]:
            cl, no = logs[~logs.noisy], logs[logs.noisy]
            worst = cl.groupby("vehicle")[c].mean().max()
            lines.append(f"| {c} | {_fmt(cl[c].mean())} | {_fmt(no[c].mean())} | {_fmt(worst)} |")
        lines.append("")
    lines += ["## Per log (clean), RMSE m/s", "",
              "| vehicle | test | NW default | NW thesis | GPR default | coverage |", "|---|---|---:|---:|---:|---:|"]
    for _, rec in logs[~logs.noisy].iterrows():
        lines.append(f"| {rec.vehicle} | {rec.test} | "
                     f"{_fmt(rec.nw_default)} | {_fmt(rec.nw_thesis)} | {_fmt(rec.gpr_default)} | "
                     f"{_fmt(rec.gpr_coverage)} |")
    r0 = ", ".join(f"{r['vehicle']} {r['r0_default']:.3g}" for r in results)
    lines += ["", f"Default r0 ('auto') per store: {r0}.", "",
              f"Simulation {sim_s:.0f} s, total {total_s:.0f} s."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None, help="folder to keep/reuse the simulated library")
    ap.add_argument("--variants", action="store_true", help="also NW default with single settings changed")
    ap.add_argument("--vehicles", nargs="*", default=None, help="held-out vehicles (default: all six)")
    ap.add_argument("--out", type=Path, default=RESULTS / "lovo.md")
    args = ap.parse_args(argv)
    started = time.perf_counter()
    lib = simulate_library(args.workers, args.cache)
    sim_s = time.perf_counter() - started
    runs = library_runs(LibrarySpec())
    print(f"simulated {lib['run'].nunique()} / {len(runs)} runs, {len(lib)} samples in {sim_s:.0f} s", flush=True)
    parts, keys = [], []
    for i, g in lib.groupby("run", sort=True):
        run = runs[i]
        parts.append(rows_of_frame(g.drop(columns="run").reset_index(drop=True), run.vehicle, run.name, "original",
                                   run.road.nominal_mu))
        keys.append(_vehicle_key(run.name))
    vehicles = list(dict.fromkeys(_vehicle_key(r.name) for r in runs))
    held = args.vehicles or vehicles
    jobs = []
    for key in held:
        others = pd.concat([p for p, k in zip(parts, keys) if k != key], ignore_index=True)
        reduced = reduce_rows(others, ReductionSettings())
        jobs.append((key, reduced, len(others), _tests_of(lib, runs, key), args.variants))
        print(f"{key}: store {len(others)} -> {len(reduced)} rows, {len(jobs[-1][3])} test logs", flush=True)
    if args.workers > 1:
        with process_pool(args.workers) as pool:
            results = list(pool.map(_job, jobs))
    else:
        results = [_job(j) for j in jobs]
    text = report(results, sim_s, time.perf_counter() - started)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
