"""``velheal demo``: the main job end to end on the shipped data.

1. build the base reference store from the base maneuver library (``velheal build-reference``);
2. regenerate the shipped lateral tests 3 and 4 (noisy logs: what a user has) from the friction each log proves
   upward (``regen --mu-from-log``) and heal with sparse admission; and at the thesis's mu 0.3, 0.5, 0.7, 0.9
   healed by the thesis's merged reduction, for comparison;
3. sweep the harsh-maneuver manifolds (flick, acceleration in turn) on the Chevrolet Equinox and heal;
4. regenerate the real Stanford run (evaluation only: it is never put into a store) at mu 0.9, 1.0, 1.1 and heal;
5. (in a process of its own, beside steps 2-4: it needs only the base store) calibrate the BMW 320i (the car of
   tests 2 and 6) on the first 10 s of its noisy step steer (measured channels only), sweep the flick and
   acceleration-in-turn manifolds of that calibrated car and heal with sparse admission, and regenerate those
   10 s with the calibrated car (around its calibrated friction) into a second healed store; compare base, the
   Equinox manifold and the calibrated car's two on held-back logs (the flick, the step steer's last 10 s, the
   lane change of another car);
6. compare base and healed stores with NW, GPR, the Kalman-filter baseline and the fused filter (NW and GPR inside)
   on the shipped noisy logs and the Stanford run's last 90 s; print the tables; write figures and one HTML report.

Every step calls the same functions as the command of the same name. ``--quick`` uses a smaller sweep grid
and fewer logs (about a third of the time).
"""

from __future__ import annotations

import contextlib
import html
import shutil
import time
from pathlib import Path

import pandas as pd

from velheal.healing.executor import process_pool
from velheal.healing.figures import regen_overlay
from velheal.atomic import OutputConflict, write_text
from velheal.healing.reference import build_reference, heal
from velheal.models.logio import data_root, load_vehicle, read_log, read_sidecar, write_log
from velheal.sim.calibrate import friction_lower_bound

from .compare import compare, format_table, load_inputs, release_memory
from .regen import DEFAULT_MUS, regen_frictions, regenerate

LATERAL = ("lat1_dlc_85kph_dry", "lat2_step_steer_70kph", "lat3_low_speed_step_steer_wet",
           "lat4_harsh_steer_ice_lt20kph", "lat5_low_speed_harsh_steer_wet", "lat6_flick_80kph")
LONGITUDINAL = ("lon1_wide_speed_range", "lon2_dlc_mu06", "lon3_accel_brake_steer_mu06")
REGEN_TESTS = ("lat3_low_speed_step_steer_wet", "lat4_harsh_steer_ice_lt20kph")
STANFORD = "stanford_20140222_01_01_03_250lm_first_half"
STANFORD_MUS = (0.9, 1.0, 1.1)
STANFORD_EVAL_S = 90.0  # the last 90 s of the shipped first half
CALIBRATION_LOG = "lat2_step_steer_70kph"  # the BMW 320i's step steer: its first CALIBRATION_S calibrate the car
CALIBRATION_S = 10.0
MARKER = ".velheal-demo"  # written first into every demo output: what makes a folder the demo's to replace


class DemoOutError(OutputConflict):
    """``--out`` is not the demo's to replace (exit 2, nothing touched)."""


def prepare_out(out: Path) -> None:
    """Make ``out`` an empty demo folder holding only its marker: a missing or empty folder is created, an
    earlier demo output (recognised by its marker) is emptied; anything else is refused (:class:`DemoOutError`)
    and left as it is."""
    if out.exists() and not out.is_dir():
        raise DemoOutError(f"{out}: --out must be a folder, a file is in the way")
    if out.is_dir() and any(out.iterdir()):
        if not (out / MARKER).is_file():
            raise DemoOutError(f"{out}: --out holds files that are not an earlier demo output (no {MARKER}); "
                               "give an empty or new folder")
        for child in out.iterdir():
            if child.name == MARKER:
                continue
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / MARKER, "velheal demo output: `velheal demo --out` may replace this folder\n")


def cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its children, the finished and the running ones."""
    import psutil

    me = psutil.Process()
    t = me.cpu_times()
    total = t.user + t.system + t.children_user + t.children_system
    for child in me.children(recursive=True):
        try:
            c = child.cpu_times()
        except psutil.Error:  # ended meanwhile: counted with its parent's children once reaped
            continue
        total += c.user + c.system + c.children_user + c.children_system
    return total


def _step(i: int, n: int, text: str) -> tuple[float, float]:
    print(f"\n[{i}/{n}] {text}", flush=True)
    return time.perf_counter(), cpu_s()


def _done(t0: tuple[float, float]) -> None:
    print(f"      done in {time.perf_counter() - t0[0]:.1f} s (CPU {cpu_s() - t0[1]:.1f} s)", flush=True)


def stanford_eval_log(out: Path) -> Path:
    """The Stanford run's last 90 s, written as its own logged test for the comparison."""
    test = read_log(data_root() / "real" / f"{STANFORD}.parquet", require=("vx", "vy"))
    f = test.frame
    tail = f[f["t"] >= f["t"].iloc[-1] - STANFORD_EVAL_S].reset_index(drop=True)
    return write_log(out / "stanford_last90s.parquet", tail, test.vehicle,
                     test={**test.test, "note": "last 90 s of the shipped first half (evaluation only)"})


def split_log(path: Path, out: Path, t_split_s: float) -> tuple[Path, Path]:
    """The logged test at ``path`` cut at ``t_split_s`` into two logged tests (``<stem>_first``, ``<stem>_rest``)."""
    test = read_log(path, require=("vx", "vy"))
    f = test.frame
    first = f[f["t"] < t_split_s].reset_index(drop=True)
    rest = f[f["t"] >= t_split_s].reset_index(drop=True)
    stem = path.name.removesuffix(".parquet")
    return (write_log(out / f"{stem}_first{t_split_s:g}s.parquet", first, test.vehicle,
                      test={**test.test, "note": f"the first {t_split_s:g} s (calibration)"}),
            write_log(out / f"{stem}_after{t_split_s:g}s.parquet", rest, test.vehicle,
                      test={**test.test, "note": f"after {t_split_s:g} s (held back from calibration)"}))


def run_demo(out: Path, quick: bool = False, workers: int = 2) -> None:
    t_all = time.perf_counter(), cpu_s()
    prepare_out(out)
    logs = data_root() / "logs"
    stores = out / "stores"
    n = 8

    t0 = _step(1, n, "base reference store from the base maneuver library (six Table 6.1 vehicles)")
    figures = out / "figures"
    rep = build_reference(stores / "base", workers=workers, figure=figures / "reduction_base.png",
                          warm_estimators=True)
    importance_figures(stores / "base", figures)
    print(f"      {rep.runs} runs, {rep.rows_before} rows -> {rep.rows_after} after K-means reduction")
    _done(t0)

    # step 5 (the calibrated test car: calibration, its sweep, its regeneration, two heals) needs only the base
    # store: with workers it runs in a process of its own beside steps 2-4 (their simulations and heals leave a
    # core idle much of the time), and its printout follows step 4; with one worker, after step 4
    title = (f"calibrate the BMW 320i on the first {CALIBRATION_S:g} s of its step steer, sweep and regenerate "
             "it, heal")
    if workers > 1:
        side = process_pool(1)
        try:
            calibrated_step = side.submit(calibrated_car_step, out, workers, quick)
            with side_by_side_threads(True):
                stanford = _steps_2_to_4(out, figures, workers, quick, n)
            print(f"\n[5/{n}] {title} (in a process of its own, beside steps 2-4)", flush=True)
            text, held_back, wall_s, cpu = calibrated_step.result()
        except BaseException:
            side.shutdown(wait=False, cancel_futures=True)  # its worker ends with this process
            raise
        side.shutdown()
    else:
        stanford = _steps_2_to_4(out, figures, workers, quick, n)
        print(f"\n[5/{n}] {title}", flush=True)
        text, held_back, wall_s, cpu = calibrated_car_step(out, workers, quick)
    print(text, end="")
    print(f"      done in {wall_s:.1f} s (CPU {cpu:.1f} s){' beside steps 2-4' if workers > 1 else ''}", flush=True)

    # the comparisons' estimators in parallel processes, one pool for all four (each worker loads a store once)
    release_memory(full=True)  # what the steps above freed, before the workers start
    with (process_pool(workers) if workers > 1 else contextlib.nullcontext()) as pool:
        t0 = _step(6, n, "compare: lateral velocity, NW / GPR / kf, base and healed stores")
        lateral = [logs / f"{name}_noisy.parquet" for name in (LATERAL[2:] if quick else LATERAL)]
        refs = [stores / s for s in ("base", "healed_regen", "healed_regen_thesis", "healed_manifold")]
        keep = pool is None  # with workers the parent keeps only handles of the stores (memory)
        vy = compare(load_inputs(lateral, refs, "vy", keep_stores=keep), ("nw", "gpr", "kf", "fused"), "vy",
                     out / "compare_vy", kernels=("nw", "gpr"), executor=pool, arbitrated=True)
        print(format_table(vy))
        real = compare(load_inputs([stanford], [stores / "base", stores / "healed_stanford"], "vy",
                                   keep_stores=keep),
                       ("nw", "gpr", "kf", "fused"), "vy", out / "compare_stanford", kernels=("nw", "gpr"),
                       executor=pool, arbitrated=True)
        print(format_table(real))
        _done(t0)

        t0 = _step(7, n, "compare: the calibrated car's manifold and regeneration against the Equinox's "
                         "manifold, held-back logs")
        held = [logs / "lat6_flick_80kph_noisy.parquet", held_back, logs / "lat1_dlc_85kph_dry_noisy.parquet"]
        cal_refs = [stores / s for s in ("base", "healed_manifold", "healed_calibrated", "healed_calibrated_regen")]
        calibrated = compare(load_inputs(held, cal_refs, "vy", keep_stores=keep), ("nw", "gpr", "kf", "fused"),
                             "vy", out / "compare_calibrated", kernels=("nw",), executor=pool, arbitrated=True)
        print(format_table(calibrated))
        _done(t0)

        t0 = _step(8, n, "compare: longitudinal velocity, NW / GPR / wheel speeds, base store")
        lon = [logs / f"{name}_noisy.parquet" for name in (LONGITUDINAL[:1] if quick else LONGITUDINAL)]
        vx = compare(load_inputs(lon, [stores / "base"], "vx", keep_stores=keep), ("nw", "gpr", "kf", "fused"),
                     "vx", out / "compare_vx", kernels=("nw",), executor=pool)
        print(format_table(vx))
        _done(t0)

    write_index(out, {"lateral velocity": vy, "Stanford run (real data), last 90 s": real,
                      "healing with the calibrated test car": calibrated, "longitudinal velocity": vx})
    print(f"\nreport: {out / 'index.html'}  (total {time.perf_counter() - t_all[0]:.0f} s, "
          f"CPU {cpu_s() - t_all[1]:.0f} s)", flush=True)


def _steps_2_to_4(out: Path, figures: Path, workers: int, quick: bool, n: int) -> Path:
    """Steps 2-4 of the demo (tests 3 and 4 regenerated, the Equinox's manifolds, the Stanford run regenerated,
    each healed into a store of its own); returns the Stanford run's evaluation log."""
    from velheal.healing.sweep import SweepSpec, envelope_share_table, lost_control_table, run_sweep

    logs = data_root() / "logs"
    stores = out / "stores"
    t0 = _step(2, n, "regenerate lateral tests 3 and 4 from the friction each log proves and at the thesis's "
                     "mu 0.3 0.5 0.7 0.9, heal")
    for name in REGEN_TESTS:
        log = logs / f"{name}_noisy.parquet"
        logged = read_log(log).frame
        proven_mus, why = regen_frictions(None, proven_mu=friction_lower_bound(logged))
        print(f"      {name}: mu {', '.join(f'{m:g}' for m in proven_mus)}, {why}")
        regenerate(log, proven_mus, out / "regen", progress=True)
        paths = regenerate(log, DEFAULT_MUS, out / "regen_thesis", progress=True)
        regen_overlay(logged,
                      {p.name.rsplit("_", 1)[-1].removesuffix(".parquet"): read_log(p).frame for p in paths},
                      figures / f"regen_{name}.png", f"{name}: logged (noisy) and regenerated (Figure 6.10)")
    heal(stores / "base", [out / "regen"], stores / "healed_regen")
    # the published protocol: the thesis's frictions, its merged reduction
    heal(stores / "base", [out / "regen_thesis"], stores / "healed_regen_thesis", mode="thesis")
    _done(t0)

    t0 = _step(3, n, "harsh-maneuver manifolds (flick, acceleration in turn) on the Chevrolet Equinox, heal")
    spec = (SweepSpec(flick_limit_ratios=(0.8, 1.0, 1.3, 1.6), ait_cross_kph=(40.0, 75.0, 105.0),
                      ait_slopes_mps2=(1.0, 2.0)) if quick else SweepSpec())
    runs = run_sweep(spec, out / "sweep", workers=workers, progress=True)
    print(f"      {len(runs)} runs; status: {runs['status'].value_counts().to_dict()}")
    print("      share of runs that left the envelope, per (vx, mu):")
    print("      " + envelope_share_table(runs).to_string().replace("\n", "\n      "))
    print("      acceleration-in-turn runs that lost control, per mu:")
    print("      " + lost_control_table(runs).to_string().replace("\n", "\n      "))
    sweep_figures(out / "sweep", runs, spec, figures)
    heal(stores / "base", [out / "sweep"], stores / "healed_manifold")
    _done(t0)

    t0 = _step(4, n, f"regenerate the real Stanford run at mu {' '.join(map(str, STANFORD_MUS))}, heal")
    # a race car beyond 150 kph and at 1 g: the thesis's stop conditions would end it early; none apply here
    regenerate(data_root() / "real" / f"{STANFORD}.parquet", STANFORD_MUS, out / "regen_stanford", stops=False,
               progress=True)
    heal(stores / "base", [out / "regen_stanford"], stores / "healed_stanford")
    stanford = stanford_eval_log(out / "eval_logs")
    _done(t0)

    return stanford


def side_by_side_threads(side_by_side: bool):
    """One OpenMP and one BLAS thread per process while steps 2-4 and step 5 run side by side.

    Each process's threads spin while they wait between the short parallel loops of K-means (every heal) and
    of BLAS, and with four threads on two cores the spinning took the other process's core: measured, steps
    2-4 42 -> 27 s and the whole demo 108 -> 97 s. The stores and the calibrated car are the same bytes
    either way (the K-means labels do not follow the thread count; the manifests' correlations are summed
    without BLAS). Alone, two threads reduce faster (4.3-5.2 s against 6.4 s wall on 200 000 rows), so the
    limit holds only here (pool workers get their share of the cores: ``executor.process_pool``)."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1 if side_by_side else None)


def calibrated_car_step(out: Path, workers: int, quick: bool) -> tuple[str, Path, float, float]:
    """The demo's step 5, in a process of its own: calibrate the BMW 320i on the first CALIBRATION_S of its noisy
    step steer, sweep that car's manifolds and heal with them, regenerate the calibration log with that car and
    heal with it. Returns what it printed, the held-back rest of the log, and its wall and CPU seconds."""
    import io
    from concurrent.futures import ThreadPoolExecutor

    from velheal.healing.sweep import SweepSpec, run_sweep

    started, cpu0 = time.perf_counter(), cpu_s()
    logs = data_root() / "logs"
    stores = out / "stores"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), side_by_side_threads(workers > 1):
        from .calibrate import run_calibration

        eval_dir = out / "eval_logs"
        calib_log, held_back = split_log(logs / f"{CALIBRATION_LOG}_noisy.parquet", eval_dir, CALIBRATION_S)
        car = out / "calibrated" / "bmw_320i.vehicle.toml"
        cal = run_calibration([calib_log], str(calib_log.with_name(calib_log.name.removesuffix(".parquet")
                                                                    + ".vehicle.toml")), car, progress=False,
                              threads=workers)
        print("      " + cal.table().replace("\n", "\n      "))
        cspec = (SweepSpec(vehicle=str(car), flick_limit_ratios=(0.8, 1.0, 1.3, 1.6), ait_cross_kph=(40.0, 75.0, 105.0),
                           ait_slopes_mps2=(1.0, 2.0)) if quick else SweepSpec(vehicle=str(car)))
        # the sweep in a thread of this process, not in worker processes of its own: beside steps 2-4 (whose
        # sweep has its two workers) these would put the demo's process tree above 2 GB (2.3 GB measured)
        with ThreadPoolExecutor(1, thread_name_prefix="velheal-sweep") as in_process:
            cruns = run_sweep(cspec, out / "sweep_calibrated", workers=1, progress=False, executor=in_process)
        print(f"      {len(cruns)} runs of the calibrated car; status: {cruns['status'].value_counts().to_dict()}")
        admission = heal(stores / "base", [out / "sweep_calibrated"], stores / "healed_calibrated").admission
        for line in admission.lines():
            print("      " + line)
        # the calibration log itself regenerated with the calibrated car (`velheal regen --vehicle CAR`)
        cal_mus, why = regen_frictions(read_sidecar(car)[2].get("calibration"))
        print(f"      regenerate the calibration log with the calibrated car: mu {', '.join(f'{m:g}' for m in cal_mus)}, "
              f"{why}")
        regenerate(calib_log, cal_mus, out / "regen_calibrated", progress=False, vehicle=load_vehicle(str(car)))
        admission = heal(stores / "base", [out / "regen_calibrated"], stores / "healed_calibrated_regen").admission
        for line in admission.lines():
            print("      " + line)

    return buf.getvalue(), held_back, time.perf_counter() - started, cpu_s() - cpu0


def importance_figures(store_path: Path, figures: Path) -> None:
    """Pearson |rho| of each feature with its target in the base store (thesis Figures 4.1 and 4.4)."""
    from velheal.estimator import ReferenceStore
    from velheal.estimator.figures import plot_importances

    store = ReferenceStore.load(store_path)
    for name in ("thesis_vx", "thesis_vy", "kinematic_vy"):
        fs = store.feature_set(name)
        plot_importances(fs.columns, store.importances(fs, "pearson"), title=f"{name}: importance F_i (eq. 3.13)",
                         ylabel="F_i", path=figures / f"importance_{name}.png")


def sweep_figures(sweep_dir: Path, runs: pd.DataFrame, spec, figures: Path) -> None:
    """The beta-r phase plane of the 80 kph, mu 0.6 flicks (Figure 6.24) and acceleration in turn (6.26)."""
    from velheal.healing.figures import acceleration_in_turn_figure, phase_plane_figure

    vehicle = spec.resolved_vehicle()
    phase_plane_figure(sweep_dir, runs, vehicle, 80.0, 0.6, figures / "sweep_flick_80kph_mu0.6.png")
    acceleration_in_turn_figure(sweep_dir, runs, vehicle, figures / "sweep_acceleration_in_turn.png",
                                mus=(0.6, 0.8))


def write_index(out: Path, tables: dict[str, pd.DataFrame]) -> Path:
    """A landing page linking the three comparison reports, with their tables and the demo's own figures."""
    parts = []
    links = {"lateral velocity": "compare_vy/report.html",
             "Stanford run (real data), last 90 s": "compare_stanford/report.html",
             "healing with the calibrated test car": "compare_calibrated/report.html",
             "longitudinal velocity": "compare_vx/report.html"}
    for title, table in tables.items():
        parts.append(f'<h2>{html.escape(title)} — <a href="{links[title]}">figures</a></h2>')
        parts.append(table.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep=""))
    for png in sorted((out / "figures").glob("*.png")):
        parts.append(f'<figure><img src="figures/{png.name}" style="max-width:900px" alt="{png.stem}">'
                     f"<figcaption>{png.stem}</figcaption></figure>")
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>velheal demo</title>"
            "<style>body{font-family:sans-serif;margin:2em} td,th{padding:2px 8px}</style></head><body>"
            "<h1>velheal demo</h1>" + "\n".join(parts) + "</body></html>")
    return write_text(out / "index.html", page)


__all__ = ["MARKER", "DemoOutError", "prepare_out", "run_demo"]
