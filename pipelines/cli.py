"""The ``velheal`` command line (CONTRACT.md section 2).

Exit codes: 0 success, 2 bad input (message on stderr naming file, column or field and row; nothing
written), 1 any other failure. No command writes onto one of its inputs or into a reference store; of two
commands writing the same ``--out`` one goes ahead, the other is refused (exit 2) at once.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import gc
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

FUSED_KERNEL = "gpr"  # estimator.fused.DEFAULT_KERNEL, literal: the parser imports no estimator (a test keeps
                      # them equal)

_QUICK_EXIT: list = []


class UsageError(ValueError):
    """Bad input found by a command before it writes anything (exit 2)."""


def _bad_input_types() -> tuple[type[BaseException], ...]:
    from velheal.atomic import OutputConflict
    from velheal.models.logio import LogError
    from velheal.estimator.store import StoreError
    from velheal.models.vehicle import VehicleError

    types: list[type[BaseException]] = [UsageError, LogError, VehicleError, OutputConflict, StoreError]
    calibration = sys.modules.get("velheal.sim.calibrate")  # only a command that calibrated can raise its error;
    if calibration is not None:  # importing it here would load MuJoCo into estimate and compare
        types.append(calibration.CalibrationError)
    return tuple(types)


def _positive_mu(text: str) -> float:
    try:
        mu = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--mu: '{text}' is not a number") from None
    if not 0.05 <= mu <= 2.0:
        raise argparse.ArgumentTypeError(f"--mu: {mu} is not a road friction coefficient (0.05-2.0)")
    return mu


def _feedback_weight(text: str) -> float:
    try:
        beta = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--kinematic-feedback: '{text}' is not a number") from None
    if not 0.0 <= beta < 1.0:
        raise argparse.ArgumentTypeError(f"--kinematic-feedback: {beta} is not a weight in [0, 1)")
    return beta


def _ensure_output_dir(path: Path, flag: str = "--out") -> None:
    if path.exists() and not path.is_dir():
        raise UsageError(f"{path}: {flag} must be a directory, a file is in the way")
    _outside_stores(path, flag)


STORE_MANIFEST = "_manifest.json"  # velheal.estimator.store.MANIFEST (a test keeps them equal), named here so
# that commands which never read a store (regen, sweep) do not import the estimator (scipy: 1-2 s of start-up)


def _store_holding(path: Path) -> Path | None:
    """The reference store folder that ``path`` is (or lies inside), if any."""
    for p in (path, *path.parents):
        if (p / STORE_MANIFEST).is_file():
            return p
    return None


def _outside_stores(out: Path, flag: str = "--out") -> None:
    store = _store_holding(out.resolve())
    if store is not None:
        raise UsageError(f"{out}: {flag} is {'' if store == out.resolve() else 'inside '}the reference store "
                         f"{store}; nothing is ever written into a store")


def _not_an_input(outputs: Iterable[Path], inputs: Iterable[Path], flag: str = "--out") -> None:
    """Refuse an output file that is one of the inputs (a log, its sidecar, or a file of an input folder)."""
    from velheal.models.logio import sidecar_path

    taken: dict[Path, Path] = {}
    for i in inputs:
        ir = Path(i).resolve()
        taken[ir] = Path(i)
        if ir.suffix in (".parquet", ".csv"):
            taken[sidecar_path(ir)] = Path(i)
    for o in outputs:
        o_r = Path(o).resolve()
        for ir, given in taken.items():
            if o_r == ir or ir.is_relative_to(o_r) or (ir.is_dir() and o_r.is_relative_to(ir)):
                raise UsageError(f"{o}: {flag} would write onto the input {given}")


@contextlib.contextmanager
def _imports():
    """A command's imports with the cyclic collector paused: they make some 10^5 objects and no garbage, and
    collecting through them cost every command 0.07-0.1 s of its start (measured: regen's imports 0.63-0.73 s
    with it, 0.56-0.58 s without). What they made lives as long as the process: frozen, later collections
    skip it."""
    paused = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if paused:
            gc.enable()


# --- commands ------------------------------------------------------------------------------

def cmd_regen(args: argparse.Namespace) -> int:
    _one_blas_thread()
    _start_fork_server(REGEN_PRELOAD)
    with _imports():
        import pandas  # noqa: F401 (to read the log)

        from velheal.healing.executor import START_METHOD, process_pool, worker_threads
        from velheal.models.logio import load_vehicle, read_sidecar, sidecar_path
        from velheal.pipelines.regen import regen_frictions, regen_name, regenerate

    if args.mu and args.mu_from_log:
        raise UsageError("--mu and --mu-from-log exclude each other (give the frictions, or let the log's "
                         "proven friction choose them)")
    out = Path(args.out)
    _ensure_output_dir(out)
    log = Path(args.log)
    vehicle = load_vehicle(args.vehicle) if args.vehicle else None
    mus = args.mu
    if not mus:
        car = Path(args.vehicle) if args.vehicle and Path(args.vehicle).suffix == ".toml" else sidecar_path(log)
        meta = read_sidecar(car)[2] if car.is_file() else {}
        proven = None
        if args.mu_from_log:
            from velheal.models.logio import REGEN_COLUMNS, read_log
            from velheal.sim.calibrate import friction_lower_bound

            proven = friction_lower_bound(read_log(log, require=REGEN_COLUMNS, trust_log=args.trust_log).frame)
        mus, why = regen_frictions(meta.get("calibration"), proven_mu=proven)
        print(f"regen: mu {', '.join(f'{m:g}' for m in mus)}: {why}", file=sys.stderr)
    stem = log.name.removesuffix(".parquet").removesuffix(".csv")
    _not_an_input([out / regen_name(stem, float(m)) for m in mus], [log])
    # one worker forked from the server simulates, in a thread per core; this process, which imported no
    # simulator, writes the logs
    pool_or_none: contextlib.AbstractContextManager = contextlib.nullcontext()
    if START_METHOD == "forkserver":
        try:
            pool_or_none = process_pool(1)
        except (NotImplementedError, OSError) as exc:  # no process pools here (e.g. no POSIX semaphores)
            warnings.warn(f"regen: no worker process ({exc}); simulating in this process", RuntimeWarning,
                          stacklevel=1)
    with pool_or_none as pool:
        paths = regenerate(log, mus=mus, out_dir=out, stops=not args.no_stop, progress=not args.quiet,
                           trust_log=args.trust_log, vehicle=vehicle, executor=pool, threads=worker_threads(1))
    for p in paths:
        print(p)
    return 0


def _new_store_path(path: Path, flag: str = "--out") -> Path:
    if path.exists():
        raise UsageError(f"{path}: {flag} already exists (reference stores are never modified in place)")
    _outside_stores(path, flag)
    return path


COMPARISON_PRELOAD = ("velheal.pipelines.preload",)  # the comparison's modules, the estimators' kernels loaded
REGEN_PRELOAD = ("velheal.sim.preload",)  # the simulator, not pandas: imported beside regen's own (pandas, pyarrow)


BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")  # executor.THREAD_VARIABLES


def _one_blas_thread() -> None:
    """For a command that only simulates (regen, sweep: no BLAS anywhere), before numpy is imported and its
    processes start: OpenBLAS gets one thread unless the user set any of these variables. Its others start with
    numpy and spin 0.1 s of CPU each in every process, beside the imports on two cores (measured: regen
    0.77-0.90 -> 0.70-0.75 s, the sweep 3.82-4.01 -> 3.66-3.76 s)."""
    if not any(v in os.environ for v in BLAS_THREAD_VARIABLES):
        os.environ["OPENBLAS_NUM_THREADS"] = "1"


def _start_fork_server(preload: tuple[str, ...] | None = None) -> None:
    """Start the fork server of this command's worker processes with ``preload`` imported (default: the
    simulator, its loop loaded; ``executor.start_fork_server``): its imports run beside this process's own."""
    from velheal.healing.executor import SIMULATOR_PRELOAD, start_fork_server

    start_fork_server(SIMULATOR_PRELOAD if preload is None else preload)


def cmd_build_reference(args: argparse.Namespace) -> int:
    if args.workers > 1:
        _start_fork_server()
    with _imports():
        from velheal.healing.library import LibrarySpec
        from velheal.healing.reference import build_reference

    out = _new_store_path(Path(args.out))
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    from velheal.models.sensors import SensorNoise

    spec = LibrarySpec(seed=args.seed, sensor_noise=SensorNoise() if args.sensor_noise else None)
    rep = build_reference(out, spec, workers=args.workers, progress=not args.quiet)
    print(f"{out}: {rep.runs} runs, {rep.rows_before} rows reduced to {rep.rows_after}")
    return 0


def cmd_heal(args: argparse.Namespace) -> int:
    with _imports():
        from velheal.estimator.store import ReferenceStore
        from velheal.healing.reference import addition_rows, heal

    out = _new_store_path(Path(args.out))
    share = args.max_added_share
    if not (math.isfinite(share) and share >= 0.0):
        raise UsageError(f"--max-added-share must be a finite number >= 0, got {share}")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    base = ReferenceStore.load(args.reference)  # a bad store is bad input: exit 2 before any work
    if args.mode == "separate" and share > 0 and int(share * len(base)) == 0:
        raise UsageError(f"--max-added-share {share:g} of the {len(base)} base rows of {args.reference} keeps "
                         "no added row; give a larger share, or 0 for no cap")
    if not 0.0 <= args.admit_quantile <= 1.0:
        raise UsageError(f"--admit-quantile must lie in [0, 1], got {args.admit_quantile}")
    addition_rows([Path(d) for d in args.add], trust_log=args.trust_log)  # every added log validated first
    from velheal.healing.admission import AdmissionSettings
    from velheal.healing.consistency import CheckSettings
    from velheal.models.logio import ESTIMATION_COLUMNS, read_log
    from velheal.models.sensors import SensorNoise

    if args.check_log and args.mode != "separate":
        raise UsageError("--check-log needs --mode separate (the thesis merge admits no rule)")
    if not (math.isfinite(args.check_tolerance) and args.check_tolerance >= 1.0):
        raise UsageError(f"--check-tolerance must be a finite number >= 1, got {args.check_tolerance}")
    check_logs = [read_log(Path(p), require=(*ESTIMATION_COLUMNS, "vx"), trust_log=args.trust_log)
                  for p in args.check_log]

    store = heal(Path(args.reference), [Path(d) for d in args.add], out, mode=args.mode,
                 reduce_again=args.reduce_again, max_added_share=share,
                 sensor_noise=SensorNoise() if args.sensor_noise else None, seed=args.seed,
                 trust_log=args.trust_log, admission=AdmissionSettings(rule=args.admit, quantile=args.admit_quantile),
                 check_logs=check_logs, check=CheckSettings(tolerance=args.check_tolerance))
    for line in store.admission.lines():
        print(line)
    by = store.manifest.get("rows_by_source", {})
    print(f"{out}: {len(store)} rows ({', '.join(f'{k} {v}' for k, v in sorted(by.items()))})")
    return 0


def cmd_estimate(args: argparse.Namespace) -> int:
    with _imports():
        from velheal.estimator.store import ReferenceStore
        from velheal.models.logio import ESTIMATION_COLUMNS, read_log
        from velheal.pipelines.estimate import (failure_summary, fitted_estimator, metrics_of, run_estimation,
                                                write_estimate)

    out = Path(args.out)
    if out.exists() and out.is_dir():
        raise UsageError(f"{out}: --out must be a file path, a folder is in the way")
    _outside_stores(out)
    healed_paths = [Path(p) for p in args.healed or ()]
    _not_an_input([out], [Path(args.log), *([Path(args.reference)] if args.reference else []), *healed_paths])
    if healed_paths and (args.method == "kf" or (args.method != "fused" and args.target != "vy")):
        raise UsageError(f"--healed: healed stores are arbitrated for --method nw/gpr --target vy and for --method "
                         f"fused, not --method {args.method} --target {args.target}")
    if args.kinematic_feedback and (args.method not in ("nw", "gpr") or args.target != "vy"):
        raise UsageError(f"--kinematic-feedback: a setting of --method nw/gpr --target vy, not --method "
                         f"{args.method} --target {args.target}")
    test = read_log(Path(args.log), require=ESTIMATION_COLUMNS, trust_log=args.trust_log)
    estimator = None
    if args.method != "kf":
        if not args.reference:
            raise UsageError(f"--method {args.method} needs --reference STORE")
        estimator = fitted_estimator(ReferenceStore.load(args.reference), args.target, args.method, args.config,
                                     kernel=args.kernel, healed=tuple(ReferenceStore.load(p) for p in healed_paths),
                                     kinematic_feedback=args.kinematic_feedback)
    est = run_estimation(test, args.target, args.method, estimator)
    write_estimate(out, est)
    if healed_paths and args.method != "fused":
        share = est.frame.attrs["store_share"]
        print("samples estimated on each store (the base store unless a healed one follows the kinematics "
              "better): " + ", ".join(f"{Path(name).name} {s:.1%}" for name, s in share.items()))
    label = f"fused ({args.kernel})" if args.method == "fused" else args.method
    if args.method == "fused":
        print(f"fused noise settings (fitted on simulator data): {est.frame.attrs['noise']}")
        print(f"corrections refused by the slip and model gates: {est.frame.attrs['rejected']}")
    if args.target in test.frame.columns:
        m = metrics_of(test, est)
        print(f"{test.name} {label} {args.target}: RMSE {m['rmse']:.4f}, r2 {m['r2']:.4f}, "
              f"max |err| {m['max_abs_err']:.4f}, {m['n_points']} points, {m['per_point_ms']:.3f} ms/estimate"
              + (f", 95 % coverage {m['coverage']:.3f}" if m['coverage'] == m['coverage'] else ""))
    failures = failure_summary(est.frame)
    if failures:
        print(f"{test.name} {args.method} {args.target}: {failures}", file=sys.stderr)
    print(out)
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    if args.workers > 1:
        _start_fork_server(COMPARISON_PRELOAD)
    with _imports():
        from velheal.pipelines.compare import compare, format_table, load_inputs

    out = Path(args.out)
    _ensure_output_dir(out)
    methods = list(dict.fromkeys(args.method))
    if any(m != "kf" for m in methods) and not args.reference:
        raise UsageError("--method nw/gpr/fused needs at least one --reference STORE")
    written = [out / "estimates", out / "figures", out / "metrics.csv", out / "metrics.json", out / "report.html"]
    _not_an_input(written, [Path(p) for p in args.logs] + [Path(r) for r in args.reference or []])
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    try:
        inputs = load_inputs([Path(p) for p in args.logs], [Path(r) for r in args.reference or []], args.target,
                             trust_log=args.trust_log, keep_stores=args.workers <= 1)
    except ValueError as exc:
        if isinstance(exc, _bad_input_types()):
            raise
        raise UsageError(str(exc)) from None
    kernels = list(dict.fromkeys(args.kernel or [FUSED_KERNEL]))
    if args.arbitrate and (args.target != "vy" or len(inputs.stores) < 2 or not {"nw", "gpr"} & set(methods)):
        raise UsageError("--arbitrate needs --target vy, --method nw or gpr and two or more --reference stores "
                         "(the first the base store)")
    table = compare(inputs, methods, args.target, out, config=args.config, progress=not args.quiet, kernels=kernels,
                    workers=args.workers, arbitrated=args.arbitrate, figures=args.figures)
    print(format_table(table))
    print(f"wrote {out / 'metrics.csv'}, {out / 'metrics.json'}, {out / 'report.html'}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    import time

    started = time.perf_counter()
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    _one_blas_thread()
    if args.scheduler is None:
        _start_fork_server()
    with _imports():
        import pandas  # noqa: F401 (the runs table at the end: imported now, beside the fork server's imports)

        from velheal.healing.executor import open_executor
        from velheal.healing.sweep import SweepSpec, envelope_share_table, lost_control_table, run_sweep
        from velheal.models.logio import TILT_LIMIT_RAD, load_vehicle  # while the fork server imports the same

    for flag, value in (("--bank-rad", args.bank_rad), ("--grade-rad", args.grade_rad)):
        if not (math.isfinite(value) and abs(value) <= TILT_LIMIT_RAD):
            raise UsageError(f"{flag} must be finite with |value| <= {TILT_LIMIT_RAD} rad (radians, not degrees), "
                             f"got {value}")
    out = Path(args.out)
    _ensure_output_dir(out)
    load_vehicle(args.vehicle)  # an unknown vehicle is bad input

    with open_executor(args.workers, args.scheduler) as ex:
        drivetrain = None if args.drivetrain == "preset" else args.drivetrain
        spec = SweepSpec(vehicle=args.vehicle, drivetrain=drivetrain, traction_control=args.traction_control,
                         bank_rad=args.bank_rad, grade_rad=args.grade_rad)
        timing: dict[str, float] = {}
        runs = run_sweep(spec, out, workers=args.workers, scheduler=args.scheduler, progress=not args.quiet,
                         force=args.force, timing=timing, executor=ex)
    print(f"{out}: {len(runs)} runs; status {runs['status'].value_counts().to_dict()}")
    print("share of runs that left the Bobier-Gerdes envelope:")
    print(envelope_share_table(runs).to_string(index=False))
    print(lost_control_table(runs).to_string(index=False))
    wall = time.perf_counter() - started  # the command's, its workers' start and runs.csv included
    print(f"simulated {timing['runs_simulated']} runs, {timing['vehicle_s']:.0f} vehicle-seconds in {wall:.1f} s "
          f"of wall time: {timing['vehicle_s'] / max(wall, 1e-9):.0f} vehicle-seconds per second")
    return 0


def cmd_vehicles(args: argparse.Namespace) -> int:
    with _imports():
        from velheal.models.logio import load_vehicle, preset_names

    for key in preset_names():
        v = load_vehicle(key)
        print(f"{key:20s} {v.name}")
        if args.assumptions:
            for k, val in v.assumptions().items():
                print(f"    {k:34s} {val}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    with _imports():
        from velheal.pipelines.calibrate import run_calibration

    if args.max_evaluations < 1:
        raise UsageError(f"--max-evaluations must be >= 1, got {args.max_evaluations}")
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    out = Path(args.out)
    vehicle_file = [Path(args.vehicle)] if Path(args.vehicle).suffix == ".toml" else []
    _not_an_input([out], [Path(p) for p in args.logs] + vehicle_file)
    _outside_stores(out)
    from velheal.sim.calibrate import CANDIDATES, HELD_BY_DEFAULT

    known = [c.key for c in CANDIDATES]
    for key in [*args.hold, *args.free]:
        if key not in known:
            raise UsageError(f"--hold/--free {key}: not a calibration candidate (one of {', '.join(known)})")
    both = sorted(set(args.hold) & set(args.free))
    if both:
        raise UsageError(f"--hold and --free both name {', '.join(both)}")
    hold = tuple(k for k in known if (k in HELD_BY_DEFAULT or k in args.hold) and k not in args.free)
    cal = run_calibration([Path(p) for p in args.logs], args.vehicle, out, mu=args.mu, hold=hold,
                          max_nfev=args.max_evaluations, progress=not args.quiet, threads=args.workers,
                          at_bound=args.at_bound, select=args.select)
    print(cal.table())
    if cal.failed_replays:
        print(f"{cal.failed_replays} of {cal.n_replays} replays diverged during the fit (counted as penalties)")
    for note in cal.notes:
        print(f"note: {note}")
    print(f"{out}: fitted {', '.join(cal.fitted) or 'nothing (no parameter identifiable)'} "
          f"({cal.n_replays} replays, {cal.wall_s:.1f} s)")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    if args.workers > 1:
        _start_fork_server()
    with _imports():
        from velheal.pipelines.demo import run_demo

    _outside_stores(Path(args.out))
    run_demo(Path(args.out), quick=args.quick, workers=args.workers)
    return 0


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "regen": cmd_regen,
    "sweep": cmd_sweep,
    "build-reference": cmd_build_reference,
    "heal": cmd_heal,
    "estimate": cmd_estimate,
    "compare": cmd_compare,
    "calibrate": cmd_calibrate,
    "vehicles": cmd_vehicles,
    "demo": cmd_demo,
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="velheal", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("regen", help="regenerate a logged test in the simulator at several road frictions")
    r.add_argument("log", help="logged test (.parquet or .csv with its .vehicle.toml sidecar)")
    r.add_argument("--mu", type=_positive_mu, action="append",
                   help="road friction (repeat; default: around the calibrated friction of a calibrated car, "
                        "else 0.3 0.5 0.7 0.9)")
    r.add_argument("--mu-from-log", action="store_true",
                   help="without --mu and a calibrated friction: start at the friction the log proves (its peak "
                        "use of the friction circle) and go up by 0.1, 0.2, 0.3")
    r.add_argument("--out", required=True, help="output directory (one logged test per mu)")
    r.add_argument("--vehicle", help="car to simulate instead of the log's sidecar: preset name or (calibrated) "
                                     "sidecar path")
    r.add_argument("--no-stop", action="store_true", help="disable the stop conditions (vx, vy, r, wheel lift)")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.add_argument("--trust-log", action="store_true",
                   help="accept logs whose channels disagree (vx vs wheel speeds, ay vs vx*r) with a warning")

    w = sub.add_parser("sweep", help="run the harsh-maneuver manifolds (flick, acceleration in turn)")
    w.add_argument("--out", required=True, help="output folder: one logged test per run and runs.csv")
    w.add_argument("--vehicle", default="chevrolet_equinox", help="preset name or sidecar path")
    w.add_argument("--drivetrain", choices=("rwd", "fwd", "awd", "preset"), default="rwd",
                   help="drivetrain of the swept car (default rwd: acceleration in turn then loses control)")
    w.add_argument("--traction-control", action="store_true", help="traction control on (default off)")
    w.add_argument("--bank-rad", type=float, default=0.0,
                   help="road bank of every run, rad (> 0: the car's left side up; default 0, level)")
    w.add_argument("--grade-rad", type=float, default=0.0, help="road grade of every run, rad (> 0: uphill)")
    w.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    w.add_argument("--scheduler", help="address of a Dask distributed scheduler (instead of local processes); "
                                       "trusted code execution: see the README")
    w.add_argument("--force", action="store_true",
                   help="start a folder made with other settings over (its sweep outputs are deleted)")
    w.add_argument("--quiet", action="store_true")

    b = sub.add_parser("build-reference", help="build the base reference store from the base maneuver library")
    b.add_argument("--out", required=True, help="new store folder")
    b.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    b.add_argument("--seed", type=int, default=0, help="seed of the library's random choices and the reduction")
    b.add_argument("--sensor-noise", action="store_true",
                   help="corrupt the rows' measured channels with automotive-grade sensor noise (models.sensors "
                        "defaults, seeded per run by --seed); truth kept. Off by default: measured not to help")
    b.add_argument("--quiet", action="store_true")

    h = sub.add_parser("heal", help="merge generated logged tests into a new, reduced reference store")
    h.add_argument("--reference", required=True, help="input store (never modified)")
    h.add_argument("--add", required=True, action="append", help="folder of logged tests (regen or sweep output)")
    h.add_argument("--out", required=True, help="new store folder")
    h.add_argument("--reduce-again", action="store_true", help="reduce the merged store once more (thesis)")
    h.add_argument("--mode", choices=("separate", "thesis"), default="separate",
                   help="separate: reduce base and additions each on their own (default); thesis: reduce the "
                        "merged set")
    h.add_argument("--max-added-share", type=float, default=0.2,
                   help="separate mode: cap the added rows at this share of the base rows (0 = no cap)")
    h.add_argument("--admit", choices=("sparse", "all"), default="sparse",
                   help="separate mode: admit generated rows only where the base store is sparse for them "
                        "(default), or all of them")
    h.add_argument("--admit-quantile", type=float, default=0.5,
                   help="sparse admission: a generated row enters when the base store is sparser around it than "
                        "around this share of its own rows (default 0.5)")
    h.add_argument("--check-log", action="append", default=[], metavar="LOG",
                   help="a logged test of the car the store is healed for (repeat; measured channels only, its vy "
                        "never read): a source (regen, manifold) whose rows make its NW estimate less consistent "
                        "with its IMU kinematics (vy' = ay - r vx) than the base store's is refused whole")
    h.add_argument("--check-tolerance", type=float, default=1.1,
                   help="kinematic check: a source is refused when a check log's residual with its rows exceeds "
                        "this times the base store's (default 1.1)")
    h.add_argument("--sensor-noise", action="store_true",
                   help="corrupt the added rows' measured channels with automotive-grade sensor noise, seeded per "
                        "test by --seed; truth kept")
    h.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (with --sensor-noise)")
    h.add_argument("--trust-log", action="store_true",
                   help="accept logs whose channels disagree (vx vs wheel speeds, ay vs vx*r) with a warning")

    e = sub.add_parser("estimate", help="estimate vx or vy of a logged test sample by sample")
    e.add_argument("log")
    e.add_argument("--reference", help="reference store (not needed for --method kf)")
    e.add_argument("--target", choices=("vx", "vy"), required=True)
    e.add_argument("--method", choices=("nw", "gpr", "kf", "fused"), required=True)
    e.add_argument("--kernel", choices=("nw", "gpr"), default=FUSED_KERNEL,
                   help=f"--method fused: the kernel estimator whose vy the filter takes (default {FUSED_KERNEL})")
    e.add_argument("--config", choices=("default", "thesis"), default="default",
                   help="estimator configuration: ours (default) or the thesis's as published")
    e.add_argument("--healed", action="append", metavar="STORE",
                   help="healed store (repeat; --method nw/gpr --target vy, or --method fused for its kernel): "
                        "--reference is the base store, and a sample takes a healed store's vy only where that "
                        "follows the IMU kinematics (vy' = ay - r vx, vx from the wheels; no truth read) clearly "
                        "better than the base's")
    e.add_argument("--kinematic-feedback", type=_feedback_weight, default=0.0, metavar="BETA",
                   help="--method nw/gpr --target vy: the previous vy fed back as a feature blends the estimate "
                        "with the IMU kinematics, BETA (fed + dt (ay - r u)) + (1 - BETA) estimate (default 0, "
                        "off; 0.5 measured on development logs: README)")
    e.add_argument("--out", required=True, help="output Parquet file")
    e.add_argument("--trust-log", action="store_true",
                   help="accept logs whose channels disagree (vx vs wheel speeds, ay vs vx*r) with a warning")

    c = sub.add_parser("compare", help="the thesis's comparison tables and figures (logs x methods x stores)")
    c.add_argument("logs", nargs="+", help="logged tests with ground truth")
    c.add_argument("--reference", action="append", help="reference store (repeat)")
    c.add_argument("--method", action="append", choices=("nw", "gpr", "kf", "fused"), required=True, help="repeat")
    c.add_argument("--kernel", action="append", choices=("nw", "gpr"),
                   help=f"--method fused: the kernel inside the filter (repeat for both; default {FUSED_KERNEL})")
    c.add_argument("--target", choices=("vx", "vy"), required=True)
    c.add_argument("--config", choices=("default", "thesis"), default="default")
    c.add_argument("--arbitrate", action="store_true",
                   help="--target vy: the first --reference is the base store; each other store also gets an "
                        "nw-arb / gpr-arb row, the base store's estimate unless that store's follows the IMU "
                        "kinematics better (estimate --healed)")
    c.add_argument("--out", required=True, help="output folder: metrics.csv/json, figures/, report.html")
    c.add_argument("--quiet", action="store_true")
    c.add_argument("--workers", type=int, default=1,
                   help="processes for the estimators (default 1; the same files but the measured times)")
    c.add_argument("--trust-log", action="store_true",
                   help="accept logs whose channels disagree (vx vs wheel speeds, ay vs vx*r) with a warning")
    c.add_argument("--figures", choices=("all", "overlay", "none"), default="all",
                   help="all (default): per log the overlay of every method and store, per estimate its panels "
                        "and worst-point figure; overlay: the overlays only; none: estimates and metrics only "
                        "(the figures are most of a comparison's time; the metrics are the same)")

    k = sub.add_parser("calibrate", help="identify the simulator's parameters of one car from its logged tests "
                                         "(measured channels only, never vy)")
    k.add_argument("logs", nargs="+", help="logged tests of the car (.parquet or .csv with sidecars)")
    k.add_argument("--vehicle", required=True, help="prior car: preset name or sidecar path")
    k.add_argument("--out", required=True, help="calibrated sidecar to write (CAR.vehicle.toml)")
    k.add_argument("--mu", type=_positive_mu, help="road friction prior for logs whose sidecar states none "
                                                   "(default: the car's [simulator] mu, else 1.0)")
    k.add_argument("--max-evaluations", type=int, default=20,
                   help="least-squares evaluations per round (default 20)")
    k.add_argument("--hold", action="append", default=[], metavar="KEY",
                   help="keep this candidate at the prior car's value (repeat)")
    k.add_argument("--free", action="append", default=[], metavar="KEY",
                   help="fit a candidate held by default: yaw_inertia_kgm2 (a sidecar's measured value), "
                        "roll_steer_front, roll_steer_rear (separated from the stiffnesses only by transients), "
                        "combined_slip_coupling (shown only by braking or driving in a turn) (repeat)")
    k.add_argument("--workers", type=int, default=2,
                   help="threads that advance the replays (default 2; the same file whatever the number)")
    k.add_argument("--at-bound", choices=("keep", "prior"), default="keep",
                   help="a fitted parameter that ends at its calibration bound: keep the bound (default), or "
                        "return it to its prior as not identifiable and refit the rest")
    k.add_argument("--select", choices=("kinematic", "cost", "single"), default="kinematic",
                   help="fit with every candidate free and with each axle's cornering stiffness held, and keep "
                        "the car whose replayed vy best obeys the log's own a_y - r v_x (default), or the "
                        "lowest least-squares cost (cost); or one fit, every candidate free (single)")
    k.add_argument("--quiet", action="store_true", help="no progress output")

    v = sub.add_parser("vehicles", help="list the vehicle presets")
    v.add_argument("--assumptions", action="store_true", help="also print every derived parameter")

    d = sub.add_parser("demo", help="the main job end to end on the shipped data")
    d.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    d.add_argument("--quick", action="store_true", help="a shorter demonstration (smaller sweep, fewer logs)")
    d.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    return p


def _exclusive(out: str | None):
    from velheal.atomic import exclusive

    return exclusive(out) if out else contextlib.nullcontext()


def main(argv: Sequence[str] | None = None) -> int:
    if not _QUICK_EXIT:  # the interpreter's last collections skip every object: 0.3-0.5 s less at the end of a
        _QUICK_EXIT.append(atexit.register(gc.freeze))  # command that imported the simulator (measured)
    parser = build_parser()
    args = parser.parse_args(argv)
    warnings.simplefilter("default")
    out = getattr(args, "out", None)
    try:
        with _exclusive(out):
            return COMMANDS[args.command](args)
    except _bad_input_types() as exc:  # evaluated when an exception arrives: after the command's own imports
        print(f"velheal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        from velheal.healing.executor import SchedulerError

        if not isinstance(exc, SchedulerError):
            raise
        print(f"velheal {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"velheal {args.command}: interrupted", file=sys.stderr)
        return 1
    except BrokenPipeError:  # the reader of stdout went away (`velheal regen ... | head -1`): no traceback
        with contextlib.suppress(OSError, ValueError):  # and none again when the interpreter flushes stdout
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
