"""``velheal compare``: the thesis's comparison tables and figures for logs x methods x reference stores.

Every row of ``metrics.csv`` comes from the estimate file written beside it (``estimates/``) through
``pipelines.estimate.metrics_of`` — the same code path as ``velheal estimate``.
"""

from __future__ import annotations

import html
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from velheal.atomic import write_text
from velheal.estimator import ReferenceStore
from velheal.estimator.figures import estimation_panels, worst_point_distribution
from velheal.healing.constants import vehicle_constants
from velheal.models.logio import ESTIMATION_COLUMNS, LoggedTest, read_log

from .estimate import failure_summary, fitted_estimator, metrics_of, run_estimation, write_estimate

METRIC_COLUMNS = ("log", "method", "reference", "target", "n_points", "total_s", "per_point_ms", "rmse", "r2",
                  "max_abs_err", "coverage", "beta_rmse_deg")


@dataclass
class CompareInputs:
    tests: list[LoggedTest]
    stores: list[tuple[str, ReferenceStore]]


def load_inputs(logs: Sequence[Path], references: Sequence[Path], target: str, *,
                trust_log: bool = False) -> CompareInputs:
    """Read and validate every log and store before any work (bad input: exit 2, nothing written)."""
    need = list(ESTIMATION_COLUMNS) + [target]
    tests = [read_log(Path(p), require=need, trust_log=trust_log) for p in logs]
    names = [t.name for t in tests]
    if len(set(names)) != len(names):
        raise ValueError(f"two logs share a name: {names}")
    stores = [(Path(r).name, ReferenceStore.load(r)) for r in references]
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


def compare(inputs: CompareInputs, methods: Sequence[str], target: str, out: Path, config: str = "default",
            progress: bool = True) -> pd.DataFrame:
    """Run every (log, method, reference); write estimates, metrics.csv/json, figures and report.html."""
    from tqdm import tqdm

    jobs = []
    for m in methods:
        if m == "kf":
            jobs.append((m, "-", None))
        else:
            jobs.extend((m, name, store) for name, store in inputs.stores)
    rows = []
    invalid: list[str] = []
    figures: list[tuple[str, str]] = []
    bar = tqdm(total=len(jobs) * len(inputs.tests), desc="compare", unit="estimate", disable=not progress)
    for method, ref_name, store in jobs:
        est = fitted_estimator(store, target, method, config) if store is not None else None
        for test in inputs.tests:
            res = run_estimation(test, target, method, est)
            tag = f"{test.name}__{method}__{ref_name if store is not None else 'none'}"
            path = write_estimate(out / "estimates" / f"{tag}.parquet", res)
            res.frame = pd.read_parquet(path)  # the metrics are those of the file a user gets
            m = metrics_of(test, res)
            failures = failure_summary(res.frame)
            if failures:
                invalid.append(f"{tag}: {failures}")
            beta = (_beta_rmse_deg(test, res.frame["estimate"].to_numpy(float), res.frame["valid"].to_numpy(bool))
                    if target == "vy" else math.nan)
            rows.append({"log": test.name, "method": method, "reference": ref_name, "target": target,
                         "n_points": m["n_points"], "total_s": res.total_s, "per_point_ms": res.per_point_ms,
                         "rmse": m["rmse"], "r2": m["r2"], "max_abs_err": m["max_abs_err"],
                         "coverage": m["coverage"], "beta_rmse_deg": beta})
            fig = estimation_panels(test, res, out / "figures" / f"{tag}.png",
                                    title=f"{test.name}: {method.upper()} on {ref_name}, {target}")
            figures.append((f"{test.name} — {method} — {ref_name}", str(fig.relative_to(out))))
            if store is not None:
                worst = worst_point_distribution(test, res, est, store, vehicle_constants(test.vehicle),
                                                 out / "figures" / f"{tag}__worst.png")
                if worst is not None:
                    figures.append((f"{test.name} — {method} — {ref_name}: reference points at the worst estimate",
                                    str(worst.relative_to(out))))
            bar.update()
    bar.close()
    for line in invalid:  # the end-of-run summary of every estimate with invalid samples
        print(line, file=sys.stderr)
    table = pd.DataFrame(rows, columns=list(METRIC_COLUMNS))
    write_text(out / "metrics.csv", table.to_csv(index=False))
    write_text(out / "metrics.json", json.dumps(_json_rows(table), indent=1))
    write_text(out / "report.html", report_html(table, figures, target))
    return table


def _json_rows(table: pd.DataFrame) -> list[dict]:
    out = []
    for rec in table.to_dict(orient="records"):
        out.append({k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in rec.items()})
    return out


def format_table(table: pd.DataFrame) -> str:
    """The thesis's table layout: test points, total run time, per-estimate time, RMSE, r^2, max error."""
    unit = "m/s"
    lines = [f"{'log':34s} {'method':6s} {'reference':22s} {'points':>6s} {'total s':>8s} {'ms/pt':>7s} "
             f"{'RMSE ' + unit:>10s} {'r2':>7s} {'max err':>8s} {'beta deg':>8s}"]
    for r in table.itertuples():
        lines.append(f"{r.log[:34]:34s} {r.method:6s} {str(r.reference)[:22]:22s} {r.n_points:6d} "
                     f"{r.total_s:8.2f} {r.per_point_ms:7.3f} {r.rmse:10.4f} {r.r2:7.3f} {r.max_abs_err:8.3f} "
                     f"{r.beta_rmse_deg:8.3f}")
    return "\n".join(lines)


def report_html(table: pd.DataFrame, figures: list[tuple[str, str]], target: str) -> str:
    """One page: the metrics table, then every figure (relative paths, so the folder can move)."""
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
    figs = "\n".join(f'<figure><img src="{html.escape(src)}" alt="{html.escape(cap)}">'
                     f"<figcaption>{html.escape(cap)}</figcaption></figure>" for cap, src in figures)
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>velheal compare: {html.escape(target)}</title>
<style>body{{font-family:sans-serif;margin:2em}} table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}} th{{background:#eee}}
figure{{display:inline-block;margin:1em}} img{{max-width:900px}}</style></head>
<body><h1>velheal compare — target {html.escape(target)}</h1>
<p>RMSE, r², max |error| in m/s; beta in degrees (sideslip from the estimate and the logged vx).</p>
<table><tr>{head}</tr>
{''.join(body)}
</table>
{figs}
</body></html>
"""


__all__ = ["METRIC_COLUMNS", "compare", "format_table", "load_inputs", "report_html"]
