"""How velheal's costs grow: with the store, the data reduced and healed, the sweep and the log (issue 14 item 5).

Every measurement runs in a child process of its own (``python -m benchmarks.scaling --child ...``), so that its
peak memory is its own: the parent reads the child's ``ru_maxrss`` from ``os.wait4`` (the largest single process)
and samples the resident memory of the child's whole process tree every 50 ms (workers included; shared pages
counted once per process, so the sum errs high).

* estimate: ms per sample of the streaming NW, GPR with store-level (``fast``) and per-estimate hyperparameters on
  stores of 10^4, 10^5 and 10^6 rows made from the base store (below), on the first 400 (GPR per estimate: 200)
  samples of the held-out noisy double lane change; ``fit_s`` is what the estimator pays once (tree, radii).
* reduce / heal: the K-means reduction (``reduce_rows``, what ``build-reference`` and a ``--mode thesis`` heal run)
  of N rows, and ``heal`` (default mode) of a base store of N rows with a fixed addition: the demo's, lateral
  tests 3 and 4 regenerated at four frictions. The store of N rows is written first by an unmeasured child.
* sweep: wall time of ``run_sweep`` (what ``velheal sweep`` runs, grid building included) for grids of
  80 runs per friction value times 2 ... 64 friction values (160 ... 5 120 runs), on 2 local processes and on a
  Dask ``LocalCluster`` of 2 single-threaded worker processes through its scheduler address (``--scheduler``).
* hour: ``velheal estimate`` (the whole command) of a log of 1/4, 1/2 and 1 hour (36 000 ... 144 000 samples)
  made by replaying the shipped noisy logs back to back (time re-based to one 40 Hz clock).

Stores of other sizes are made from the base store's rows (113 892): smaller ones by a seeded sub-sample
without replacement; larger ones by whole copies of every row plus a seeded sub-sample for the remainder, every
copy after the first with Gaussian jitter of 1 % of each numeric column's standard deviation on every
numeric column (features, targets, mu), so that no two rows coincide and the neighbourhoods fill as a store of
that many distinct manoeuvre samples would.

Run: ``python -m benchmarks.scaling`` (full: about 35 min on the shared 2 cores) or ``--quick`` (a few minutes: the small
sizes of each part); ``--parts estimate,reduce,...`` picks parts; results go to ``benchmarks/results/scaling.md``
and ``scaling.json``, the figure to ``benchmarks/results/figures/scaling.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"
SEED = 0
JITTER = 0.01
TEST_LOG = "lat1_dlc_85kph_dry_noisy"
PARTS = ("estimate", "reduce", "heal", "sweep", "hour")
FULL = {"estimate": (10_000, 100_000, 1_000_000), "reduce": (100_000, 300_000, 1_000_000, 3_000_000, 10_000_000),
        "heal": (100_000, 300_000, 1_000_000, 3_000_000, 10_000_000), "sweep": (2, 4, 16, 64),
        "hour": (0.25, 0.5, 1.0)}
QUICK = {"estimate": (10_000,), "reduce": (30_000, 100_000), "heal": (30_000,), "sweep": (2,),
         "hour": (1 / 64, 1 / 32)}
HOUR_SAMPLES = 144_000
MEMORY_HEADROOM = 0.6  # a size runs only if its peak, extrapolated linearly from the last one, fits in this share


# --- children ---------------------------------------------------------------------------------------------

def scaled_rows(base_path: str, n: int, seed: int = SEED):
    """The base store's rows made into ``n`` rows (module docstring: sub-sample, or copies with 1 % jitter)."""
    import pandas as pd

    from velheal.estimator import ReferenceStore

    base = ReferenceStore.load(base_path, verify=False).table
    rng = np.random.default_rng(seed)
    m = len(base)
    if n <= m:
        return base.iloc[np.sort(rng.choice(m, n, replace=False))].reset_index(drop=True)
    numeric = [c for c in base.columns if base[c].dtype.kind == "f"]
    sigma = base[numeric].std().to_numpy() * JITTER
    copies, rest = divmod(n, m)

    def jittered(part):
        part = part.copy()
        part[numeric] = part[numeric].to_numpy() + rng.normal(size=(len(part), len(numeric))) * sigma
        return part

    parts = [base, *(jittered(base) for _ in range(1, copies))]
    if rest:
        parts.append(jittered(base.iloc[np.sort(rng.choice(m, rest, replace=False))]))
    return pd.concat(parts, ignore_index=True)


def child_makestore(base: str, n: int, out: str) -> dict:
    from velheal.estimator import ReferenceStore

    rows = scaled_rows(base, n)
    ReferenceStore.from_rows(rows, rows_before=len(rows)).write(out)
    return {"rows": len(rows)}


def child_estimate(base: str, n: int) -> dict:
    from velheal.estimator import KernelEstimator, ReferenceStore
    from velheal.healing.constants import vehicle_constants
    from velheal.models.logio import data_root, read_log

    t0 = time.perf_counter()
    store = ReferenceStore.from_rows(scaled_rows(base, n), rows_before=n)
    make_s = time.perf_counter() - t0
    test = read_log(data_root() / "logs" / f"{TEST_LOG}.parquet")
    vehicle = vehicle_constants(test.vehicle)
    out = {"rows": len(store), "make_store_s": make_s}
    for name, kw, samples in (("nw", {"method": "nw"}, 400),
                              ("gpr_fast", {"method": "gpr", "hyperparameters": "fast"}, 400),
                              ("gpr", {"method": "gpr"}, 200)):
        t0 = time.perf_counter()
        est = KernelEstimator("vy", speed="log", **kw).fit(store)
        est.predict(test.frame.iloc[:8], vehicle)  # compilation, first calls
        out[f"{name}_fit_s"] = time.perf_counter() - t0
        frame = test.frame.iloc[:samples]
        out[f"{name}_ms"] = min(1e3 * est.predict(frame, vehicle).attrs["elapsed_s"] / samples for _ in range(3))
    return out


def child_reduce(store: str) -> dict:
    from velheal.estimator import ReferenceStore
    from velheal.healing.reduction import ReductionSettings
    from velheal.healing.reference import reduce_rows

    t0 = time.perf_counter()
    rows = ReferenceStore.load(store, verify=False).table
    load_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    kept = reduce_rows(rows, ReductionSettings())
    return {"rows": len(rows), "kept": len(kept), "load_s": load_s, "reduce_s": time.perf_counter() - t0}


def child_heal(store: str, add: str, out: str) -> dict:
    from velheal.healing.reference import heal

    t0 = time.perf_counter()
    healed = heal(Path(store), [Path(add)], Path(out))
    return {"rows_out": len(healed), "heal_s": time.perf_counter() - t0}


def sweep_spec(n_mu: int):
    from velheal.healing.sweep import SweepSpec

    mus = (0.4, 0.6, 0.8, 0.9) if n_mu == 4 else tuple(round(float(m), 4) for m in np.linspace(0.3, 1.0, n_mu))
    return SweepSpec(mus=mus)


def child_sweep(n_mu: int, out: str, dask: bool) -> dict:
    from velheal.healing.sweep import run_sweep

    t0 = time.perf_counter()
    if not dask:
        runs = run_sweep(sweep_spec(n_mu), out, workers=2, progress=False)
        return {"runs": len(runs), "sweep_s": time.perf_counter() - t0,
                "vehicle_s": float(runs["duration_s"].sum())}
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        start_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        runs = run_sweep(sweep_spec(n_mu), out, scheduler=cluster.scheduler_address, progress=False)
        wall = time.perf_counter() - t1
    return {"runs": len(runs), "sweep_s": wall, "cluster_start_s": start_s,
            "vehicle_s": float(runs["duration_s"].sum())}


def make_hour_log(out: Path, hours: float) -> Path:
    """The shipped noisy logs replayed back to back up to ``hours`` (144 000 samples an hour), one 40 Hz clock;
    the vehicle sidecar is the first log's (the constants only scale features; timing is what is measured)."""
    import pandas as pd

    from velheal.models.logio import data_root, read_log, write_log

    logs = sorted((data_root() / "logs").glob("*_noisy.parquet"))
    first = read_log(logs[0])
    frames = [read_log(p).frame for p in logs]
    n = int(round(hours * HOUR_SAMPLES))
    reps = -(-n // sum(len(f) for f in frames))
    df = pd.concat(frames * reps, ignore_index=True).iloc[:n].copy()
    df["t"] = np.arange(n) * 0.025
    return write_log(out, df, first.vehicle, test={**first.test, "note": f"{n} samples replayed from the shipped "
                                                                         "noisy logs (benchmark)"})


# --- the parent's measurement -----------------------------------------------------------------------------

def _tree_memory(pid: int, pss: bool) -> tuple[int, int]:
    """The resident memory of ``pid`` and its descendants, summed (bytes): RSS (shared pages counted in every
    process) and, with ``pss``, PSS (each shared page split among the processes that share it; 0 without)."""
    import psutil

    try:
        p = psutil.Process(pid)
        procs = [p, *p.children(recursive=True)]
    except psutil.Error:
        return 0, 0
    rss = proportional = 0
    for q in procs:
        try:
            rss += q.memory_info().rss
            proportional += q.memory_full_info().pss if pss else 0
        except (psutil.Error, AttributeError):
            pass
    return rss, proportional


def measure(argv: list[str], env: dict | None = None) -> dict:
    """Run ``argv`` as a child: wall time, ru_maxrss of the child (MB), sampled peaks of its process tree (MB:
    the RSS sum and the PSS sum, which counts a page its workers share with the fork server once),
    and the JSON of its last stdout line (children of this module), or its exit code."""
    started = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})
    peak = [0, 0]
    done = threading.Event()

    def sample() -> None:
        n = 0
        while not done.is_set():  # PSS (reading every process's smaps) every fourth sample
            rss, pss = _tree_memory(proc.pid, pss=n % 4 == 0)
            peak[0], peak[1] = max(peak[0], rss), max(peak[1], pss)
            n += 1
            done.wait(0.05)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    out_box: dict = {}
    reader = threading.Thread(target=lambda: out_box.update(out=proc.stdout.read(), err=proc.stderr.read()),
                              daemon=True)
    reader.start()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - started
    done.set()
    reader.join()
    sampler.join()
    proc.returncode = os.waitstatus_to_exitcode(status)
    result = {"wall_s": wall, "maxrss_mb": usage.ru_maxrss / 1024, "tree_peak_mb": peak[0] / 2**20,
              "tree_pss_mb": peak[1] / 2**20,
              "exit": proc.returncode}
    lines = [ln for ln in out_box.get("out", "").splitlines() if ln.startswith("{")]
    if proc.returncode != 0:
        result["error"] = out_box.get("err", "")[-2000:]
    elif lines:
        result["child"] = json.loads(lines[-1])
    return result


def me(*args) -> list[str]:
    return [sys.executable, "-m", "benchmarks.scaling", "--child", *map(str, args)]


def fits(last: dict | None, last_n: float, n: float, share: float = MEMORY_HEADROOM) -> bool:
    """Whether a run of size n fits in ``share`` of the available memory, extrapolating the last peak linearly."""
    if last is None:
        return True
    import psutil

    need = max(last["tree_peak_mb"], last["maxrss_mb"]) * n / last_n
    return need < share * psutil.virtual_memory().available / 2**20


def run_estimate(base: str, sizes, log) -> list[dict]:
    rows = []
    for n in sizes:
        r = measure(me("estimate", base, n))
        rows.append({"rows": n, **r, **r.get("child", {})})
        log(f"estimate {n}: {rows[-1]}")
    return rows


def run_data(kind: str, base: str, sizes, work: Path, add: Path | None, log, budget_s: float,
             memory_share: float = MEMORY_HEADROOM) -> list[dict]:
    rows, last, last_n = [], None, None
    for n in sizes:
        if not fits(last, last_n, n, memory_share):
            rows.append({"rows": n, "skipped": "the extrapolated peak memory does not fit"})
            log(f"{kind} {n}: skipped (memory)")
            break
        if last is not None and (est := (last["wall_s"] + rows[-1]["prep_wall_s"]) * n / last_n) > budget_s:
            rows.append({"rows": n, "skipped": f"projected {est:.0f} s (linear from {last_n:,}) > {budget_s:.0f} s"})
            log(f"{kind} {n}: skipped (time)")
            break
        store = work / f"store_{n}"
        prep = measure(me("makestore", base, n, store))
        if prep["exit"] != 0:
            rows.append({"rows": n, "skipped": f"making the store failed: {prep.get('error', '')[-300:]}"})
            break
        if kind == "reduce":
            r = measure(me("reduce", store))
        else:
            r = measure(me("heal", store, add, work / f"healed_{n}"))
            subprocess.run(["rm", "-rf", str(work / f"healed_{n}")], check=False)
        subprocess.run(["rm", "-rf", str(store)], check=False)
        rows.append({"rows": n, "prep_wall_s": prep["wall_s"], "prep_peak_mb": prep["tree_peak_mb"], **r,
                     **r.get("child", {})})
        log(f"{kind} {n}: {rows[-1]}")
        if r["exit"] != 0:
            break
        last, last_n = r, n
    return rows


def regen_addition(work: Path) -> Path:
    """The demo's first addition: lateral tests 3 and 4 (noisy) regenerated at mu 0.3 0.5 0.7 0.9 (not measured)."""
    from velheal.models.logio import data_root

    out = work / "regen"
    for name in ("lat3_low_speed_step_steer_wet", "lat4_harsh_steer_ice_lt20kph"):
        subprocess.run([sys.executable, "-m", "velheal", "regen", str(data_root() / "logs" / f"{name}_noisy.parquet"),
                        "--out", str(out), "--quiet"], check=True)
    return out


def run_sweeps(sizes, work: Path, log, budget_s: float) -> tuple[list[dict], Path | None]:
    rows, first_out = [], None
    for n_mu in sizes:
        for dask in (False, True):
            if rows and (est := _projected(rows, dask, n_mu)) > budget_s:
                rows.append({"n_mu": n_mu, "dask": dask, "skipped": f"projected {est:.0f} s > {budget_s:.0f} s"})
                log(f"sweep {n_mu} dask={dask}: skipped")
                continue
            out = work / f"sweep_{n_mu}_{'dask' if dask else 'local'}"
            r = measure(me("sweep", n_mu, out, int(dask)))
            rows.append({"n_mu": n_mu, "dask": dask, **r, **r.get("child", {})})
            log(f"sweep {n_mu} dask={dask}: {rows[-1]}")
            if first_out is None and r["exit"] == 0:
                first_out = out
            elif r["exit"] == 0:
                subprocess.run(["rm", "-rf", str(out)], check=False)
    return rows, first_out


def _projected(rows: list[dict], dask: bool, n_mu: int) -> float:
    done = [r for r in rows if r.get("dask") == dask and "sweep_s" in r and r.get("exit") == 0]
    if not done:
        return 0.0
    return done[-1]["sweep_s"] * n_mu / done[-1]["n_mu"]


def run_hour(sizes, work: Path, base: str, log) -> list[dict]:
    rows = []
    for hours in sizes:
        path = make_hour_log(work / f"hour_{hours:g}.parquet", hours)
        for method in ("nw", "gpr"):
            out = work / f"est_{hours:g}_{method}.parquet"
            r = measure([sys.executable, "-m", "velheal", "estimate", str(path), "--reference", base,
                         "--target", "vy", "--method", method, "--out", str(out)])
            rows.append({"hours": hours, "samples": int(round(hours * HOUR_SAMPLES)), "method": method, **r})
            log(f"hour {hours} {method}: {rows[-1]}")
            out.unlink(missing_ok=True)
    return rows


# --- report -----------------------------------------------------------------------------------------------

def _fmt(x, nd=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return ""
    return f"{x:.{nd}f}" if isinstance(x, float) else str(x)


def report(res: dict) -> str:
    lines = [f"# benchmarks/scaling.py ({res['mode']}), {res['date']}, 2 cores shared; load before: {res['load']}",
             ""]
    if res.get("estimate"):
        lines += ["## Estimate time per sample vs store size (vy, kinematic_vy, u from the log)", "",
                  "| store rows | NW ms | GPR fast ms | GPR per-estimate ms | NW fit s | GPR fit s | GPR fast fit s "
                  "| peak MB |", "|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in res["estimate"]:
            lines.append(f"| {r['rows']:,} | {_fmt(r.get('nw_ms'))} | {_fmt(r.get('gpr_fast_ms'))} | "
                         f"{_fmt(r.get('gpr_ms'))} | {_fmt(r.get('nw_fit_s'), 2)} | {_fmt(r.get('gpr_fit_s'), 2)} | "
                         f"{_fmt(r.get('gpr_fast_fit_s'), 2)} | {_fmt(r.get('tree_peak_mb'), 0)} |")
        lines.append("")
    for kind, col in (("reduce", "reduce_s"), ("heal", "heal_s")):
        if res.get(kind):
            lines += [f"## {'K-means reduction' if kind == 'reduce' else 'heal (default mode)'} vs rows", "",
                      f"| rows | {col} | rows kept/out | wall s (child) | peak MB (tree) | ru_maxrss MB | note |",
                      "|---:|---:|---:|---:|---:|---:|---|"]
            for r in res[kind]:
                kept = r.get("kept", r.get("rows_out"))
                lines.append(f"| {r['rows']:,} | {_fmt(r.get(col), 1)} | {_fmt(kept)} | {_fmt(r.get('wall_s'), 1)} "
                             f"| {_fmt(r.get('tree_peak_mb'), 0)} | {_fmt(r.get('maxrss_mb'), 0)} | "
                             f"{r.get('skipped', r.get('error', '')[-120:] if r.get('exit') else '')} |")
            lines.append("")
    if res.get("sweep"):
        lines += ["## Sweep wall time vs runs (2 local processes; Dask LocalCluster of 2 workers)", "",
                  "| runs | friction values | executor | sweep s | process wall s | vehicle-s | vehicle-s per s "
                  "| cluster start s | peak MB (tree) | note |", "|---:|---:|---|---:|---:|---:|---:|---:|---:|---|"]
        for r in res["sweep"]:
            rate = r["vehicle_s"] / r["sweep_s"] if r.get("vehicle_s") and r.get("sweep_s") else None
            lines.append(f"| {_fmt(r.get('runs', 80 * r['n_mu']))} | {r['n_mu']} | "
                         f"{'dask' if r['dask'] else 'local'} | {_fmt(r.get('sweep_s'), 1)} | "
                         f"{_fmt(r.get('wall_s'), 1)} | "
                         f"{_fmt(r.get('vehicle_s'), 0)} | {_fmt(rate, 0)} | {_fmt(r.get('cluster_start_s'), 1)} | "
                         f"{_fmt(r.get('tree_peak_mb'), 0)} | {r.get('skipped', '')} |")
        lines.append("")
    if res.get("hour"):
        lines += ["## `velheal estimate` of a long log (whole command: start, load, features, estimate, write)", "",
                  "| hours | samples | method | wall s | ms per sample | peak MB |", "|---:|---:|---|---:|---:|---:|"]
        for r in res["hour"]:
            lines.append(f"| {r['hours']:g} | {r['samples']:,} | {r['method']} | {_fmt(r['wall_s'], 1)} | "
                         f"{_fmt(1e3 * r['wall_s'] / r['samples'], 3)} | {_fmt(r['tree_peak_mb'], 0)} |")
        lines.append("")
    return "\n".join(lines)


def _linear(ax, xs, ys) -> None:
    """A grey line proportional to x through the first point: where a curve leaves it, it bends."""
    if len(xs) > 1:
        ax.loglog([xs[0], xs[-1]], [ys[0], ys[0] * xs[-1] / xs[0]], ":", color="grey", lw=1)


def figure(res: dict, path: Path) -> None:
    from velheal.plotting import plt, save_figure

    present = [bool(res.get("estimate")), bool(res.get("reduce") or res.get("heal")), bool(res.get("sweep")),
               bool(res.get("hour"))]  # a panel for each part that ran
    if not any(present):
        return
    shape = (2, 2) if sum(present) > 2 else (1, sum(present))
    fig, grid = plt.subplots(*shape, figsize=(5 * shape[1], 4 * shape[0]), squeeze=False)
    free = iter(grid.ravel())
    axes = {i: next(free) for i, on in enumerate(present) if on}
    for rest in free:
        rest.set_visible(False)
    dummy = plt.figure()  # draws the parts that did not run, never saved
    for i in range(4):
        axes.setdefault(i, dummy.add_subplot())
    ax = axes[0]
    est = res.get("estimate", [])
    for key, label in (("nw_ms", "NW"), ("gpr_fast_ms", "GPR fast"), ("gpr_ms", "GPR per estimate")):
        pts = [(r["rows"], r[key]) for r in est if key in r]
        if pts:
            ax.loglog(*zip(*pts), "o-", label=label)
    ax.set(xlabel="store rows", ylabel="ms per sample", title="estimate vs store size")
    ax.legend()
    ax = axes[1]
    for kind, key, label in (("reduce", "reduce_s", "reduction"), ("heal", "heal_s", "heal")):
        pts = [(r["rows"], r[key]) for r in res.get(kind, []) if key in r]
        mem = [(r["rows"], r["tree_peak_mb"] / 1024) for r in res.get(kind, []) if key in r]
        if pts:
            ax.loglog(*zip(*pts), "o-", label=f"{label} s")
            ax.loglog(*zip(*mem), "s--", label=f"{label} peak GB")
            _linear(ax, *zip(*pts))
    ax.set(xlabel="rows", title="reduction, heal: time s, peak GB (dotted: linear)")
    ax.legend()
    ax = axes[2]
    for dask in (False, True):
        pts = [(r["runs"], r["sweep_s"]) for r in res.get("sweep", []) if r.get("dask") == dask and "runs" in r]
        if pts:
            ax.loglog(*zip(*pts), "o-", label="Dask LocalCluster (2 workers)" if dask else "2 local processes")
            _linear(ax, *zip(*pts))
    ax.set(xlabel="runs", ylabel="wall s", title="sweep (dotted: linear)")
    ax.legend()
    ax = axes[3]
    for method in ("nw", "gpr"):
        rows = [r for r in res.get("hour", []) if r["method"] == method]
        if rows:
            ax.loglog([r["samples"] for r in rows], [r["wall_s"] for r in rows], "o-", label=f"{method} wall s")
            ax.loglog([r["samples"] for r in rows], [r["tree_peak_mb"] / 1024 for r in rows], "s--",
                      label=f"{method} peak GB")
            _linear(ax, [r["samples"] for r in rows], [r["wall_s"] for r in rows])
    ax.set(xlabel="log samples (144 000 = 1 hour)", title="velheal estimate of a long log (dotted: linear)")
    ax.legend()
    plt.close(dummy)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        kind, *args = argv[1:]
        fn = {"makestore": lambda b, n, o: child_makestore(b, int(n), o),
              "estimate": lambda b, n: child_estimate(b, int(n)),
              "reduce": child_reduce, "heal": child_heal,
              "sweep": lambda n, o, d: child_sweep(int(n), o, bool(int(d)))}[kind]
        print(json.dumps(fn(*args)), flush=True)
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", help="the base store (default: build it into the work folder, ~100 s)")
    ap.add_argument("--quick", action="store_true", help="the small sizes only (a few minutes)")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}")
    ap.add_argument("--work", help="work folder (default: a temporary one)")
    ap.add_argument("--sweep-budget-s", type=float, default=300.0,
                    help="skip a sweep size whose wall time, extrapolated from the last, exceeds this")
    ap.add_argument("--data-budget-s", type=float, default=900.0,
                    help="skip a reduce/heal size whose time, extrapolated linearly from the last, exceeds this")
    ap.add_argument("--data-sizes", help="comma-separated row counts for the reduce and heal parts (default: "
                    "10^5, 3*10^5, 10^6, 3*10^6, 10^7; --quick: its small sizes)")
    ap.add_argument("--memory-share", type=float, default=MEMORY_HEADROOM,
                    help="skip a reduce/heal size whose peak memory, extrapolated linearly from the last, exceeds "
                         "this share of the available memory")
    ap.add_argument("--out", default=str(RESULTS / "scaling"), help="results stem (.md, .json)")
    args = ap.parse_args(argv)
    parts = [p for p in args.parts.split(",") if p]
    unknown = set(parts) - set(PARTS)
    if unknown:
        ap.error(f"unknown part(s) {', '.join(sorted(unknown))}")
    sizes = dict(QUICK if args.quick else FULL)
    if args.data_sizes:
        sizes["reduce"] = sizes["heal"] = tuple(int(float(v)) for v in args.data_sizes.split(",") if v)
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        work = Path(tmp)
        base = args.store
        if base is None:
            from velheal.healing.reference import build_reference

            base = str(build_reference(work / "base", progress=False).path)
        log = lambda s: print(s, flush=True)  # noqa: E731
        res: dict = {"mode": "quick" if args.quick else "full", "date": time.strftime("%Y-%m-%d %H:%M UTC",
                                                                                       time.gmtime()),
                     "load": " ".join(f"{x:.2f}" for x in os.getloadavg())}
        stem = Path(args.out)

        def save() -> None:
            from velheal.atomic import write_text

            stem.parent.mkdir(parents=True, exist_ok=True)
            write_text(stem.with_suffix(".json"), json.dumps(res, indent=1, default=float) + "\n")
            write_text(stem.with_suffix(".md"), report(res) + "\n")
            figure(res, RESULTS / "figures" / f"{stem.name}.png")

        if "estimate" in parts:
            res["estimate"] = run_estimate(base, sizes["estimate"], log)
            save()
        if "hour" in parts:
            res["hour"] = run_hour(sizes["hour"], work, base, log)
            save()
        if "sweep" in parts:
            res["sweep"], _ = run_sweeps(sizes["sweep"], work, log, args.sweep_budget_s)
            save()
        if "reduce" in parts:
            res["reduce"] = run_data("reduce", base, sizes["reduce"], work, None, log, args.data_budget_s,
                                     args.memory_share)
            save()
        if "heal" in parts:
            add = regen_addition(work)
            res["heal"] = run_data("heal", base, sizes["heal"], work, add, log, args.data_budget_s,
                                   args.memory_share)
            save()
        print(report(res))


if __name__ == "__main__":
    main()
