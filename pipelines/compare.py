"""``velheal compare``: the thesis's comparison tables and figures for logs x methods x reference stores.

Every row of ``metrics.csv`` comes from the estimate file written beside it (``estimates/``) through
``pipelines.estimate.metrics_of`` — the same code path as ``velheal estimate``.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import html
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from velheal.atomic import write_text
from velheal.estimator import ReferenceStore
from velheal.estimator.figures import estimation_panels, methods_overlay, worst_point_distribution
from velheal.estimator.fused import DEFAULT_KERNEL
from velheal.estimator.metrics import kinematic_residual_rms
from velheal.estimator.selection import clear_tree_cache
from velheal.estimator.store import MANIFEST_HASH, StoreError
from velheal.healing.constants import vehicle_constants
from velheal.models.logio import ESTIMATION_COLUMNS, LoggedTest, read_log

from .estimate import Estimation, failure_summary, fitted_estimator, metrics_of, run_estimation, write_estimate

METRIC_COLUMNS = ("log", "method", "reference", "target", "n_points", "total_s", "per_point_ms", "rmse", "r2",
                  "max_abs_err", "coverage", "beta_rmse_deg", "kernel", "setup_s", "kinematic_residual_mps",
                  "model_weight_mean")
WARM_UP_SAMPLES = 8  # estimated once, untimed, before a job's first log: compilation and first-call costs


@dataclass
class CompareInputs:
    tests: list[LoggedTest]
    stores: list[tuple[str, ReferenceStore | StoreHandle]]


@dataclass(frozen=True)
class StoreHandle:
    """A store checked on disk and let go: its folder (``name``) and manifest, what a parallel comparison's
    parent needs (its workers load the store itself, verified against the manifest's hash)."""

    name: str
    manifest: dict


def load_inputs(logs: Sequence[Path], references: Sequence[Path], target: str, *,
                trust_log: bool = False, keep_stores: bool = True) -> CompareInputs:
    """Read and validate every log and store before any work (bad input: exit 2, nothing written).

    ``keep_stores=False`` (a comparison whose estimators run in worker processes): each store is loaded and
    verified, then kept only as a :class:`StoreHandle`, so that the parent never holds the stores' tables."""
    need = list(ESTIMATION_COLUMNS) + [target]
    tests = [read_log(Path(p), require=need, trust_log=trust_log) for p in logs]
    names = [t.name for t in tests]
    if len(set(names)) != len(names):
        raise ValueError(f"two logs share a name: {names}")
    stores = []
    for r in references:
        store = ReferenceStore.load(r)
        if not keep_stores:
            store = StoreHandle(str(store.name), dict(store.manifest))
            release_memory()
        stores.append((Path(r).name, store))
    if len({n for n, _ in stores}) != len(stores):
        raise ValueError("two reference stores share a folder name; give them distinct names")
    return CompareInputs(tests, stores)


def _beta_rmse_deg(test: LoggedTest, estimate: np.ndarray, valid: np.ndarray) -> float:
    f = test.frame
    if not {"vx", "vy"} <= set(f.columns):
        return math.nan
    vx = f["vx"].to_numpy(dtype=float)
    keep = valid & np.isfinite(estimate) & (np.abs(vx) > 1.0)
    if not keep.any():
        return math.nan
    beta = np.arctan2(f["vy"].to_numpy(dtype=float), vx)
    beta_est = np.arctan2(estimate, vx)
    return float(np.degrees(np.sqrt(np.mean((beta_est[keep] - beta[keep]) ** 2))))


def _jobs(inputs: CompareInputs, methods: Sequence[str], kernels: Sequence[str]) -> list[tuple]:
    """``(method, kernel, reference name, store)`` per estimator of the comparison, in the table's order."""
    jobs = []
    for m in methods:
        if m == "kf":
            jobs.append((m, "", "-", None))
        elif m == "fused":
            jobs.extend((m, k, name, store) for k in kernels for name, store in inputs.stores)
        else:
            jobs.extend((m, "", name, store) for name, store in inputs.stores)
    return jobs


STORE_CACHE = 1  # stores a compare worker keeps loaded (jobs are handed out store by store; memory: issue 14 item 6)
_STORES: dict[tuple[str, str], ReferenceStore] = {}


def _worker_store(path: str, digest: str) -> ReferenceStore:
    """The store at ``path`` in a worker process (loaded and verified once, kept for the next jobs); a store
    whose manifest no longer hashes to ``digest`` (changed on disk since the parent loaded it) is refused."""
    key = (path, digest)
    store = _STORES.pop(key, None)
    if store is None:
        while len(_STORES) >= STORE_CACHE:  # the old store goes before the new one is read: one at a time
            _STORES.pop(next(iter(_STORES)))
        clear_tree_cache()  # the old store's trees
        release_memory(full=True)
        store = ReferenceStore.load(path)
        if store.manifest.get(MANIFEST_HASH) != digest:
            raise StoreError(path, "changed on disk while the comparison ran")
    _STORES[key] = store
    while len(_STORES) > STORE_CACHE:
        _STORES.pop(next(iter(_STORES)))
    return store


def release_memory(*, full: bool = False) -> None:
    """Collect garbage and hand the freed heap back to the system (glibc ``malloc_trim``; elsewhere a no-op
    beyond the collection): a store's many small objects otherwise keep the process's resident size after the
    store is gone (issue 14 item 6: the demo's process tree stays under 2 GB).

    What survives a collection is then frozen (``gc.freeze``: modules, the store, its trees), so that the next
    collection scans only what came since, a job's estimates and figures (0.07 s per job otherwise, about 150
    jobs in the demo); ``full`` (a worker moving to another store) unfreezes first, so that nothing that has
    become garbage since is kept."""
    import ctypes
    import gc

    if full:
        gc.unfreeze()
    gc.collect()
    gc.freeze()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _store_ref(store: ReferenceStore | StoreHandle | None):
    """What a worker is sent for a store: its folder and manifest hash when it was loaded from disk (a worker
    loads it once), else the store itself."""
    if store is None:
        return None
    digest = store.manifest.get(MANIFEST_HASH)
    if digest and Path(store.name).is_dir():
        return (store.name, digest)
    if isinstance(store, StoreHandle):
        raise StoreError(store.name, "has no manifest hash: a worker cannot verify it")
    return store


def _written(test: LoggedTest, res: Estimation, path: Path, ref_name: str, kernel: str, setup_s: float
             ) -> tuple[dict, str]:
    """Write ``res`` as ``path`` and read it back (``res.frame`` becomes the file a user gets, whose numbers the
    metrics are); returns the metrics row and the invalid-sample summary."""
    write_estimate(path, res)
    res.frame = pd.read_parquet(path)
    m = metrics_of(test, res)
    beta = kin = math.nan
    if res.target == "vy":
        vy, valid = res.frame["estimate"].to_numpy(float), res.frame["valid"].to_numpy(bool)
        beta = _beta_rmse_deg(test, vy, valid)
        f = test.frame  # vy-blind: how far the estimate is from the IMU's kinematics (no truth read)
        kin = kinematic_residual_rms(np.where(valid, vy, np.nan), f["ay"], f["yaw_rate"], f["vx"])
    row = {"log": test.name, "method": res.method, "reference": ref_name, "target": res.target,
           "n_points": m["n_points"], "total_s": res.total_s, "per_point_ms": res.per_point_ms,
           "rmse": m["rmse"], "r2": m["r2"], "max_abs_err": m["max_abs_err"],
           "coverage": m["coverage"], "beta_rmse_deg": beta, "kernel": kernel,
           "setup_s": setup_s, "kinematic_residual_mps": kin,
           "model_weight_mean": (float(res.frame["model_weight"].mean()) if "model_weight" in res.frame
                                 else math.nan)}
    return row, failure_summary(res.frame)


def _arbitrated(inputs: CompareInputs, jobs: list[tuple], results: list[dict], target: str, out: Path
                ) -> list[dict]:
    """For each nw/gpr method, the first store taken as the base and each other store as a healed one: the
    arbiter's estimate (:func:`~velheal.estimator.arbiter.arbitrate`, the same choice as ``estimate --healed``)
    from the two estimates already made, as one more job result (kernel ``arb``, reference the healed store)."""
    from velheal.estimator.arbiter import ArbiterSettings, arbitrate, kinematic_rate

    settings = ArbiterSettings()
    base_name = inputs.stores[0][0]
    frames = {(job[0], job[2], name): (fr, total) for job, r in zip(jobs, results) if not job[1]
              for (name, _, fr), total in zip(r["frames"], r["totals"])}
    extra = []
    for method in dict.fromkeys(job[0] for job in jobs if job[0] in ("nw", "gpr")):
        for healed_name, _ in inputs.stores[1:]:
            rows, invalid, kept = [], [], []
            for test in inputs.tests:
                (fb, tb), (fh, th) = frames[(method, base_name, test.name)], frames[(method, healed_name, test.name)]
                started = time.perf_counter()
                chosen, ms = arbitrate(np.column_stack([fb["estimate"], fh["estimate"]]),
                                       np.column_stack([fb["valid"], fh["valid"]]),
                                       kinematic_rate(test.frame, vehicle_constants(test.vehicle).wheel_radius_m),
                                       settings)
                frame = fb.where(pd.Series(chosen == 0, index=fb.index), fh, axis=0).astype(fb.dtypes)
                frame = frame.assign(store=chosen, kinematic_ms_base=ms[:, 0],
                                     kinematic_ms_chosen=ms[np.arange(len(ms)), chosen])
                res = Estimation(frame, tb + th + time.perf_counter() - started, method, target)
                tag = f"{test.name}__{method}-arb__{healed_name}"
                row, failures = _written(test, res, out / "estimates" / f"{tag}.parquet", healed_name, "arb",
                                         math.nan)
                if failures:
                    invalid.append(f"{tag}: {failures}")
                rows.append(row)
                kept.append((test.name, f"{method}-arb / {healed_name}", res.frame))
            extra.append({"rows": rows, "figures": [], "invalid": invalid, "frames": kept, "totals": []})
    return extra


FIGURES = ("all", "overlay", "none")  # compare's figures: every kind, one overlay per log, or none


def _run_job(job: tuple, tests: Sequence[LoggedTest], target: str, out: Path, config: str,
             figures_kind: str = "all") -> dict:
    """One estimator (``job`` from :func:`_jobs`, its store given or as a :func:`_store_ref`) on every test:
    estimate files, figures (``figures_kind`` "all": its panels and worst-point figure per test); returns the
    metric rows, figures, estimate frames and invalid-sample lines."""
    method, kernel, ref_name, store = job
    if isinstance(store, tuple):
        store = _worker_store(*store)
    started = time.perf_counter()
    est = fitted_estimator(store, target, method, config, kernel=kernel or DEFAULT_KERNEL) if store is not None else None
    if tests:  # what a user pays once per (method, store): fit, tree build, compilation, first calls
        first = tests[0]
        run_estimation(replace(first, frame=first.frame.iloc[:WARM_UP_SAMPLES].reset_index(drop=True)),
                       target, method, est)
    setup_s = time.perf_counter() - started
    label = f"{method}-{kernel}" if kernel else method
    rows, figures, invalid, frames = [], [], [], []
    draw = figures_kind == "all"
    for test in tests:
        res = run_estimation(test, target, method, est,
                             keep_features=draw and store is not None and method != "fused")
        tag = f"{test.name}__{label}__{ref_name if store is not None else 'none'}"
        row, failures = _written(test, res, out / "estimates" / f"{tag}.parquet", ref_name, kernel, setup_s)
        if failures:
            invalid.append(f"{tag}: {failures}")
        rows.append(row)
        frames.append((test.name, f"{label} / {ref_name}", res.frame))
        if not draw:
            continue
        fig = estimation_panels(test, res, out / "figures" / f"{tag}.png",
                                title=f"{test.name}: {label.upper()} on {ref_name}, {target}")
        figures.append((f"{test.name} — {label} — {ref_name}", str(fig.relative_to(out))))
        if store is not None and method != "fused":
            worst = worst_point_distribution(test, res, est, store, vehicle_constants(test.vehicle),
                                             out / "figures" / f"{tag}__worst.png")
            if worst is not None:
                figures.append((f"{test.name} — {method} — {ref_name}: reference points at the worst estimate",
                                str(worst.relative_to(out))))
    del est
    release_memory()  # a job's estimator, trees aside, and its figures' heap
    return {"rows": rows, "figures": figures, "invalid": invalid, "frames": frames,
            "totals": [row["total_s"] for row in rows]}


def _overlay(test: LoggedTest, curves: list[tuple[str, pd.DataFrame]], target: str, out: Path) -> str:
    fig = methods_overlay(test, curves, target, out / "figures" / f"{test.name}__all.png",
                          title=f"{test.name}: every method and reference, {target}")
    return str(fig.relative_to(out))


def compare(inputs: CompareInputs, methods: Sequence[str], target: str, out: Path, config: str = "default",
            progress: bool = True, kernels: Sequence[str] = (DEFAULT_KERNEL,), *, workers: int = 1,
            executor: cf.Executor | None = None, arbitrated: bool = False, figures: str = "all") -> pd.DataFrame:
    """Run every (log, method, reference); write estimates, metrics.csv/json, figures and report.html.

    ``figures``: "all" (per log the overlay of every method and store; per estimate the thesis's panels and,
    for nw/gpr, the reference points at the worst estimate), "overlay" (the overlays only) or "none" (estimates
    and metrics only: the figures cost most of a comparison's time). The metrics do not depend on it.

    ``arbitrated`` (vy, two or more stores): the first store is the base, and for nw and gpr each other store
    also gets a row ``<method>-arb`` (kernel ``arb``): the base store's estimate unless that store's follows the
    IMU kinematics better (``velheal estimate --healed``), made from the two estimates (no estimator more).

    ``kernels``: the kernel(s) inside ``fused`` (one fused row per kernel, its name in the ``kernel`` column).
    ``workers`` > 1 (or an ``executor``, e.g. a :func:`~velheal.healing.executor.process_pool` kept open over
    several comparisons): the estimators run in parallel processes, one (method, store) each, handed out store
    by store; every file and table is the same as one process writes (a job's numbers do not depend on where
    it runs), except the measured times."""
    from tqdm import tqdm

    if figures not in FIGURES:
        raise ValueError(f"figures must be one of {', '.join(FIGURES)}, got {figures!r}")
    jobs = _jobs(inputs, methods, kernels)
    if arbitrated and (target != "vy" or len(inputs.stores) < 2 or not {"nw", "gpr"} & set(methods)):
        raise ValueError("arbitrated: needs --target vy, --method nw or gpr and two or more stores (the first "
                         "the base store)")
    bar = tqdm(total=len(jobs) * len(inputs.tests), desc="compare", unit="estimate", disable=not progress)
    results: list[dict | None] = [None] * len(jobs)
    if executor is None and workers <= 1:
        if any(isinstance(s, StoreHandle) for _, s in inputs.stores):
            raise ValueError("a comparison in one process needs the stores loaded (load_inputs keep_stores=True)")
        for i, job in enumerate(jobs):
            results[i] = _run_job(job, inputs.tests, target, out, config, figures)
            bar.update(len(inputs.tests))
        if arbitrated:
            results += _arbitrated(inputs, jobs, results, target, out)
        overlays = [_overlay(test, [(lab, fr) for r in results for name, lab, fr in r["frames"]
                                    if name == test.name], target, out) for test in inputs.tests
                    if figures != "none"]
    else:
        from velheal.healing.executor import process_pool

        with contextlib.ExitStack() as stack:
            ex = executor if executor is not None else stack.enter_context(process_pool(workers))
            # store by store (a worker loads each store once), the store-less jobs last
            order = sorted(range(len(jobs)), key=lambda i: (jobs[i][3] is None, _store_rank(inputs, jobs[i][3]), i))
            futures = {ex.submit(_run_job, (*jobs[i][:3], _store_ref(jobs[i][3])), inputs.tests, target, out,
                                 config, figures): i for i in order}
            for fut in cf.as_completed(futures):
                results[futures[fut]] = fut.result()
                bar.update(len(inputs.tests))
            if arbitrated:
                results += _arbitrated(inputs, jobs, results, target, out)
            drawn = [ex.submit(_overlay, test, [(lab, fr) for r in results for name, lab, fr in r["frames"]
                                                if name == test.name], target, out) for test in inputs.tests
                     if figures != "none"]
            overlays = [f.result() for f in drawn]
    bar.close()
    rows = [row for r in results for row in r["rows"]]
    for line in (line for r in results for line in r["invalid"]):  # the end-of-run summary of invalid samples
        print(line, file=sys.stderr)
    drawn_figures = [(f"{test.name} — every method", src) for test, src in zip(inputs.tests, overlays)]
    drawn_figures += [f for r in results for f in r["figures"]]
    table = pd.DataFrame(rows, columns=list(METRIC_COLUMNS))
    write_text(out / "metrics.csv", table.to_csv(index=False))
    write_text(out / "metrics.json", json.dumps(_json_rows(table), indent=1))
    stores = {name: store.manifest.get("inputs", []) for name, store in inputs.stores}
    write_text(out / "report.html", report_html(table, drawn_figures, target, stores))
    return table


def _store_rank(inputs: CompareInputs, store: ReferenceStore | None) -> int:
    return next((i for i, (_, s) in enumerate(inputs.stores) if s is store), len(inputs.stores))


def _json_rows(table: pd.DataFrame) -> list[dict]:
    out = []
    for rec in table.to_dict(orient="records"):
        out.append({k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in rec.items()})
    return out


def format_table(table: pd.DataFrame) -> str:
    """The thesis's table layout: test points, total run time, per-estimate time, RMSE, r^2, max error; then
    the sideslip RMSE and the vy-blind kinematic residual (:func:`~velheal.estimator.metrics.kinematic_residual`)."""
    unit = "m/s"
    lines = [f"{'log':34s} {'method':9s} {'reference':22s} {'points':>6s} {'total s':>8s} {'ms/pt':>7s} "
             f"{'RMSE ' + unit:>10s} {'r2':>7s} {'max err':>8s} {'beta deg':>8s} {'kin m/s':>8s}"]
    for r in table.itertuples():
        method = f"{r.method}-{r.kernel}" if isinstance(r.kernel, str) and r.kernel else r.method
        lines.append(f"{r.log[:34]:34s} {method:9s} {str(r.reference)[:22]:22s} {r.n_points:6d} "
                     f"{r.total_s:8.2f} {r.per_point_ms:7.3f} {r.rmse:10.4f} {r.r2:7.3f} {r.max_abs_err:8.3f} "
                     f"{r.beta_rmse_deg:8.3f} {r.kinematic_residual_mps:8.3f}")
    return "\n".join(lines)


def best_table(table: pd.DataFrame) -> pd.DataFrame:
    """RMSE per log (rows) x method/reference (columns), with sideslip RMSE (deg) for vy: the summary at a glance."""
    t = table.assign(column=[f"{m}-{k}" if isinstance(k, str) and k else m for m, k in zip(table["method"],
                                                                                            table["kernel"])])
    t["column"] = t["column"] + " / " + t["reference"].astype(str)
    return t.pivot_table(index="log", columns="column", values="rmse", sort=False)


def _summary_html(table: pd.DataFrame, target: str) -> str:
    pivot = best_table(table)
    beta = None
    if target == "vy":
        t = table.assign(column=[f"{m}-{k}" if isinstance(k, str) and k else m for m, k in zip(table["method"],
                                                                                                table["kernel"])])
        t["column"] = t["column"] + " / " + t["reference"].astype(str)
        beta = t.pivot_table(index="log", columns="column", values="beta_rmse_deg", sort=False)
    head = "<tr><th>log</th>" + "".join(f"<th>{html.escape(str(c))}</th>" for c in pivot.columns) + "</tr>"
    body = []
    for log, row in pivot.iterrows():
        best = np.nanmin(row.to_numpy(float)) if np.isfinite(row.to_numpy(float)).any() else math.nan
        cells = []
        for col, v in row.items():
            if not math.isfinite(v):
                cells.append("<td></td>")
                continue
            text = f"{v:.4f}"
            if beta is not None and col in beta.columns and math.isfinite(beta.loc[log, col]):
                text += f" <small>({beta.loc[log, col]:.2f}°)</small>"
            cells.append(f"<td><b>{text}</b></td>" if v == best else f"<td>{text}</td>")
        body.append(f"<tr><th>{html.escape(str(log))}</th>{''.join(cells)}</tr>")
    return f"<table>{head}{''.join(body)}</table>"


def report_html(table: pd.DataFrame, figures: list[tuple[str, str]], target: str,
                stores: dict[str, list] | None = None) -> str:
    """One page: RMSE per log x method/reference (best in bold, sideslip in degrees), what each store was built
    from, the full metrics table, then every figure (relative paths, so the folder can move)."""
    head = "".join(f"<th>{html.escape(c)}</th>" for c in table.columns)
    body = []
    for rec in table.itertuples(index=False):
        cells = []
        for v in rec:
            if isinstance(v, float):
                cells.append(f"<td>{'' if not math.isfinite(v) else f'{v:.4g}'}</td>")
            else:
                cells.append(f"<td>{html.escape(str(v))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    store_list = ""
    if stores:
        items = []
        for name, inputs in stores.items():
            groups: dict[str, int] = {}
            for i in inputs:
                if i.get("path"):
                    parent = str(Path(i["path"]).parent) if str(i["path"]).endswith((".parquet", ".csv")) else i["path"]
                    groups[parent] = groups.get(parent, 0) + 1
            what = "; ".join(f"{k} ({n} logs)" if n > 1 else k for k, n in groups.items()) or "unknown"
            items.append(f"<li><b>{html.escape(name)}</b>: built from {html.escape(what)}</li>")
        store_list = "<h2>Reference stores</h2><ul>" + "".join(items) + "</ul>"
    figs = "\n".join(f'<figure><img src="{html.escape(src)}" alt="{html.escape(cap)}">'
                     f"<figcaption>{html.escape(cap)}</figcaption></figure>" for cap, src in figures)
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>velheal compare: {html.escape(target)}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}} th{{background:#eee}}
figure{{display:inline-block;margin:1em}} img{{max-width:900px}}</style></head>
<body><h1>velheal compare — target {html.escape(target)}</h1>
<h2>RMSE (m/s) per log; best per log in bold{"; sideslip RMSE in degrees in brackets" if target == "vy" else ""}</h2>
{_summary_html(table, target)}
{store_list}
<h2>Every row</h2>
<p>RMSE, r², max |error| in m/s; beta in degrees (sideslip from the estimate and the logged vx).</p>
<table><tr>{head}</tr>
{''.join(body)}
</table>
<h2>Figures</h2>
{figs}
</body></html>
"""


__all__ = ["METRIC_COLUMNS", "best_table", "compare", "format_table", "load_inputs", "report_html"]
