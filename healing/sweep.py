"""Harsh-maneuver manifolds (thesis section 6.4.1): the flick and acceleration-in-turn sweep, envelope labels.

The grid (``SweepSpec`` -> ``grid``): flicks at constant speed x friction x steering level, the first step at
``limit_ratio`` times the steady-state limit steering-wheel angle of that (vehicle, speed, mu) from
``models.steady_state.limit_steer`` (levels 0.6-1.6: from just below the limit to well past it), the counter-steer
1.5 times larger; acceleration in turn (vx ramped 10 -> 150 kph) at constant steering, each level the limit
steering angle of a *crossing speed* (30-120 kph), so that every ramp crosses the steady-state limit on its way
up, x ramp slopes x the same frictions. The default grid has 160 + 160 = 320 runs (a flick level clipped at
``max_swa_deg`` like the level before it is left out: the same run; none is at the default speeds).
Flicks at 20 and 30 kph (``flick_speeds_kph=(20, 30, 40, 60, 80, 100)``, 375 runs) reach low-speed harsh
steering; measured in the demo they moved lateral test 5 (25-35 kph) from 0.160 to 0.138 m/s for NW but a
held-out D-class flick at 60 kph healed only to 0.77x instead of 0.18x, so the default keeps the thesis's speeds.

Drivetrain and driver: the Equinox preset is all-wheel drive. Measured on this simulator over the default
160 acceleration-in-turn runs, the share that lost control (|vy|, |r| or wheel-lift stop) at mu 0.4/0.6/0.8/0.9:
AWD with traction control 48/53/75/88 %, AWD without TC 25/0/10/13 % (most reach 150 kph), RWD with TC
5/25/55/73 % (TC holds the speed below the limit on low friction), RWD without TC 100/100/98/98 % (power
oversteer). The sweep therefore drives the Equinox as RWD with traction control off (``SweepSpec.drivetrain``,
``traction_control``); ABS stays on.

Every sample is labelled against the Bobier–Gerdes envelope of its own vx and the run's mu
(``envelope_inside``, ``envelope_exceedance``); every run gets one row in ``runs.csv`` (``RUNS_COLUMNS``).
Execution, resume and failure handling: see ``run_sweep``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import math
import os
import tomllib
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from velheal.atomic import OutputConflict, write_many, write_text
from velheal.models.envelope import envelope, exceedance
from velheal.models.logio import LOG_COLUMNS, load_vehicle, log_files, sidecar_path, sidecar_text
from velheal.models.vehicle import Vehicle
from velheal.sim.maneuvers import Maneuver, acceleration_in_turn, flick
from velheal.sim.runs import MAX_TILT_RAD, SAMPLE_DT_S, DriverSettings, Road, Run, StopConditions

if TYPE_CHECKING:  # pandas is imported where a table is made: the workers write their runs without it
    import pandas as pd

FLICK = "flick"
AIT = "acceleration in turn"
SOURCE = "manifold"
MIN_ENVELOPE_VX_MPS = 0.5  # below this the envelope (r_max = mu g / vx) is not defined: samples count as inside
LOST_CONTROL_REASONS = ("vy_max", "yaw_rate_max", "wheel_lift")

RUNS_COLUMNS = (
    "id", "maneuver", "speed_kph", "slope_mps2", "swa_deg", "level", "limit_ratio", "limit_swa_deg", "mu",
    "vehicle", "drivetrain", "traction_control", "status", "stop_reason", "stop_time_s", "n_samples",
    "duration_s", "max_exceedance", "share_outside", "t_first_outside_s", "lost_control",
)


@dataclass(frozen=True)
class SweepSpec:
    """The sweep's grid, vehicle and driver. Angles at the steering wheel (deg), speeds in kph, slopes m/s^2."""

    vehicle: str = "chevrolet_equinox"  # preset key, display name, or a sidecar path
    drivetrain: str | None = "rwd"  # override of the preset's drivetrain; None keeps it (see module docstring)
    traction_control: bool = False
    mus: tuple[float, ...] = (0.4, 0.6, 0.8, 0.9)
    flick_speeds_kph: tuple[float, ...] = (40.0, 60.0, 80.0, 100.0)
    flick_limit_ratios: tuple[float, ...] = (0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.45, 1.6)
    flick_counter_ratio: float = 1.5
    flick_hold_s: float = 0.8
    flick_duration_s: float = 6.0
    ait_cross_kph: tuple[float, ...] = (30.0, 40.0, 50.0, 60.0, 75.0, 90.0, 105.0, 120.0)
    ait_slopes_mps2: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 3.0)
    ait_v0_kph: float = 10.0
    ait_v1_kph: float = 150.0
    max_swa_deg: float = 700.0  # largest |swa| of any run, counter-steer included (the contract allows 4 pi)
    batch_size: int = 8  # vehicles a worker simulates at once (slots of its refilling batch); no result depends on it
    stops: StopConditions = field(default_factory=StopConditions)
    bank_rad: float = 0.0  # road bank (> 0: left side up) and grade (> 0: uphill) of every run (sim.simulator.Road)
    grade_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("bank_rad", "grade_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and abs(value) <= MAX_TILT_RAD):
                raise ValueError(f"SweepSpec: {name} must be finite with |{name}| <= {MAX_TILT_RAD} rad, got {value}")

    def road(self, mu: float) -> Road:
        road = Road.uniform(mu)
        return road.tilted(self.bank_rad, self.grade_rad) if (self.bank_rad or self.grade_rad) else road

    def resolved_vehicle(self) -> Vehicle:
        v = load_vehicle(self.vehicle)
        return v.replace(drivetrain=self.drivetrain) if self.drivetrain else v

    def driver(self) -> DriverSettings:
        return DriverSettings(traction_control=self.traction_control)


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid. ``speed_kph``: the flick's speed, or the acceleration-in-turn crossing speed (where
    its constant steering reaches the steady-state limit); ``limit_ratio``: the flick's first step over the
    limit angle (NaN for acceleration in turn); ``slope_mps2`` NaN for flicks."""

    id: str
    maneuver: str
    mu: float
    swa_deg: float
    level: int
    speed_kph: float
    limit_swa_deg: float
    limit_ratio: float = math.nan
    slope_mps2: float = math.nan
    counter_ratio: float = math.nan
    hold_s: float = math.nan
    duration_s: float = math.nan
    v0_kph: float = math.nan
    v1_kph: float = math.nan

    def build(self) -> Maneuver:
        if self.maneuver == FLICK:
            return flick(self.speed_kph, self.swa_deg, self.counter_ratio, self.hold_s, self.duration_s)
        if self.maneuver == AIT:
            return acceleration_in_turn(self.swa_deg, self.slope_mps2, self.v0_kph, self.v1_kph)
        raise ValueError(f"run {self.id}: unknown maneuver {self.maneuver!r}")

    def params(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if not (isinstance(v, float) and math.isnan(v))}


def limit_swa_deg(vehicle: Vehicle, speed_kph: float, mu: float) -> float:
    """Steady-state limit steering-wheel angle (deg) at a speed (kph) and friction (casadi, Fiala bicycle).

    Kept on disk (``models.diskcache``): the default grid's 48 limits cost 1.2 s of CPU (continuation and Newton
    solves) at every sweep's start, in the parent while its workers start. Keyed by the sources of
    ``models.steady_state`` and ``models.vehicle``, the casadi version, the vehicle's fields, speed and mu; the
    value is its repr (the same float)."""
    import casadi

    from velheal.models import steady_state
    from velheal.models import vehicle as vehicle_module
    from velheal.models.diskcache import cached, source

    def solve() -> str:
        return repr(math.degrees(steady_state.limit_steer(vehicle, speed_kph / 3.6, mu)) * vehicle.steering_ratio)

    parts = [source(steady_state.__file__), source(vehicle_module.__file__), casadi.__version__, repr(vehicle),
             repr(float(speed_kph)), repr(float(mu))]
    return cached("limit-swa-deg", parts, solve, float)


def grid(spec: SweepSpec = SweepSpec()) -> list[RunSpec]:
    """The runs of a sweep in a fixed order (flicks by speed, mu, level; then acceleration in turn by mu, slope,
    level), each with a stable id such as ``flick_v080_mu0.6_l3`` or ``ait_a1.5_mu0.6_l3``."""
    vehicle = spec.resolved_vehicle()
    runs = []
    for v in spec.flick_speeds_kph:
        for mu in spec.mus:
            lim = limit_swa_deg(vehicle, v, mu)
            cap = math.floor(1e3 * spec.max_swa_deg / max(1.0, spec.flick_counter_ratio)) / 1e3
            last = None
            for lvl, ratio in enumerate(spec.flick_limit_ratios):
                swa = min(round(ratio * lim, 3), cap)
                if swa == last:
                    continue  # clipped at max_swa_deg like the level before: the same run
                last = swa
                runs.append(RunSpec(f"flick_v{v:03.0f}_mu{mu:g}_l{lvl}", FLICK, mu, swa, lvl, v,
                                    round(lim, 3), limit_ratio=ratio, counter_ratio=spec.flick_counter_ratio,
                                    hold_s=spec.flick_hold_s, duration_s=spec.flick_duration_s))
    for mu in spec.mus:
        lims = [limit_swa_deg(vehicle, v, mu) for v in spec.ait_cross_kph]
        for a in spec.ait_slopes_mps2:
            for lvl, (v, lim) in enumerate(zip(spec.ait_cross_kph, lims)):
                runs.append(RunSpec(f"ait_a{a:g}_mu{mu:g}_l{lvl}", AIT, mu, round(min(lim, spec.max_swa_deg), 3),
                                    lvl, v, round(lim, 3), slope_mps2=a, v0_kph=spec.ait_v0_kph,
                                    v1_kph=spec.ait_v1_kph))
    ids = [r.id for r in runs]
    if len(set(ids)) != len(ids):
        raise ValueError("sweep grid has duplicate run ids (two speeds, frictions or slopes print alike)")
    return runs


def expected_duration_s(r: RunSpec) -> float:
    """How long run ``r`` lasts if no stop condition ends it (s): its maneuver's duration."""
    if r.maneuver == FLICK:
        return float(r.duration_s)
    return abs(r.v1_kph - r.v0_kph) / 3.6 / r.slope_mps2


def work_units(runs: Sequence[RunSpec], n_units: int) -> list[list[RunSpec]]:
    """The runs dealt into ``n_units`` queues of similar length, each longest first (so that the slots of a
    refilling batch empty on short runs at the end): sorted by expected duration, then dealt back and forth
    (0, 1, .., n-1, n-1, .., 0, ..) so that neighbours in the grid, which stop alike, are spread evenly: on the
    default grid, 4 queues on 2 workers use 97 % of the slot time the two could give (dealt in turn: 92 %;
    benchmarks/bench_sim.py). The partition only balances the work: a run's bytes do not depend on its queue,
    its slot or its neighbours."""
    def cost(r: RunSpec) -> float:
        try:
            c = float(expected_duration_s(r))
        except (TypeError, ZeroDivisionError):
            return 0.0
        return c if math.isfinite(c) else 0.0

    ordered = sorted(runs, key=lambda r: (-cost(r), r.id))
    k = max(1, min(n_units, len(ordered)))
    units: list[list[RunSpec]] = [[] for _ in range(k)]
    for i, r in enumerate(ordered):
        j = i % (2 * k)
        units[j if j < k else 2 * k - 1 - j].append(r)
    return [u for u in units if u]


# --- envelope labels ---------------------------------------------------------------------------

def envelope_labels(frame: pd.DataFrame | Mapping[str, Any], vehicle: Vehicle,
                    mu: float) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: inside the Bobier–Gerdes envelope of its own vx and ``mu`` (bool), and the exceedance.

    Uses ``beta`` (rad) and ``yaw_rate`` (rad/s) of ``frame`` (a DataFrame or its columns); samples slower than
    0.5 m/s count as inside (exceedance 0).
    """
    vx = np.asarray(frame["vx"], dtype=float)
    beta = np.asarray(frame["beta"], dtype=float)
    r = np.asarray(frame["yaw_rate"], dtype=float)
    ok = np.isfinite(vx) & (vx >= MIN_ENVELOPE_VX_MPS)
    vx_safe = np.where(ok, vx, 1.0)
    env_1 = envelope(vehicle, 1.0, mu)  # r_max = mu g / vx: the 1 m/s envelope scaled per sample
    env = dataclasses.replace(env_1, vx=vx_safe, r_max=env_1.r_max / vx_safe)
    exc = np.where(ok, exceedance(env, beta, r), 0.0)
    exc = np.where(np.isfinite(exc), exc, 0.0)
    return exc <= 0.0, exc


def _run_figures(frame: pd.DataFrame | Mapping[str, Any]) -> dict[str, Any]:
    t = np.asarray(frame["t"], dtype=float)
    outside = ~np.asarray(frame["envelope_inside"], dtype=bool)
    exc = np.asarray(frame["envelope_exceedance"], dtype=float)
    n = len(t)
    first = t[np.argmax(outside)] if outside.any() else math.nan
    return {"n_samples": n,
            "duration_s": float(t[-1]) if n else 0.0,
            "max_exceedance": float(exc.max()) if n else 0.0,
            "share_outside": float(outside.mean()) if n else 0.0,
            "t_first_outside_s": float(first)}


def _finite_prefix(frame: pd.DataFrame) -> pd.DataFrame:
    cols = [c for c in LOG_COLUMNS if c in frame.columns]
    bad = ~np.isfinite(frame[cols].to_numpy(dtype=float)).all(axis=1)
    return frame.iloc[:int(np.argmax(bad))] if bad.any() else frame


# --- the worker ----------------------------------------------------------------------------------

def _finite_inputs(maneuver: Maneuver, dt_s: float = 0.005) -> bool:
    """Steering and speed finite over the whole run. A non-finite input makes MuJoCo reset the whole batch's
    state at t = 0 without the simulator noticing (every vehicle of the batch then reports 'ok' from rest), so
    such a run is refused before it joins a batch."""
    t = np.arange(0.0, maneuver.duration_s + dt_s, dt_s)
    with np.errstate(invalid="ignore", over="ignore"):
        return bool(np.isfinite(maneuver.swa(t)).all() and np.isfinite(maneuver.vx(t)).all())


def simulate_batch(vehicle: Vehicle, driver: DriverSettings, stops: StopConditions, runs: Sequence[RunSpec],
                   out_dir: str, write_ids: Sequence[str], slots: int = 8,
                   tilt_rad: tuple[float, float] = (0.0, 0.0)) -> dict[str, dict[str, Any]]:
    """Simulate the runs named in ``write_ids`` as one queue through a refilling batch of ``slots`` vehicles
    (one compiled MuJoCo model), label them, and write (atomically) ``<id>.parquet`` + ``<id>.vehicle.toml``
    whose ``[test]`` table holds the run's parameters, envelope figures, status and stop reason. A run that
    cannot be built or raises is written as failed. ``tilt_rad``: the road's (bank, grade) of every run.
    Returns each written run's ``[test]`` table as its sidecar reads back (id -> table, in the queue's order:
    numpy floats as floats, no None), so that the parent builds ``runs.csv`` without reading the files again."""
    from velheal.sim.simulator import simulate

    out = Path(out_dir)
    todo = set(write_ids)
    runs = [r for r in runs if r.id in todo]
    built, errors = [], {}
    for r in runs:
        try:
            maneuver = r.build()
        except Exception as exc:  # absurd parameters: recorded, the batch goes on
            errors[r.id] = f"invalid: {type(exc).__name__}: {exc}"
            continue
        if not _finite_inputs(maneuver):
            errors[r.id] = "invalid: non-finite steering or speed input"
            continue
        built.append(Run(vehicle, maneuver, SweepSpec(bank_rad=tilt_rad[0], grade_rad=tilt_rad[1]).road(r.mu), stops,
                         driver, r.id))
    try:
        results = {res.run.name: res for res in simulate(built, slots=slots)} if built else {}
    except Exception:  # one run broke the batch: each run alone, so the others still count
        results = {}
        for run in built:
            try:
                results[run.name] = simulate(run)
            except Exception as exc:
                errors[run.name] = f"exception: {type(exc).__name__}: {exc}"
    written, files = {}, []
    for r in runs:
        if r.id not in todo:
            continue
        test = {"maneuver": r.maneuver, "mu": r.mu, "source": SOURCE, **r.params(),
                "vehicle": vehicle.name, "drivetrain": vehicle.drivetrain,
                "traction_control": driver.traction_control}
        if any(tilt_rad):
            test.update(bank_rad=float(tilt_rad[0]), grade_rad=float(tilt_rad[1]))
        res = results.get(r.id)
        if res is None:
            import pandas as pd

            frame = pd.DataFrame({c: pd.Series(dtype=float) for c in LOG_COLUMNS})
            frame["envelope_inside"] = pd.Series(dtype=bool)
            frame["envelope_exceedance"] = pd.Series(dtype=float)
            test.update(status="failed", stop_reason=errors.get(r.id, "not simulated"), stop_time_s=math.nan)
        else:
            if res.failed:
                frame = _finite_prefix(res.frame)
            else:  # its columns: the frame's bytes without the frame (logio.parquet_bytes)
                frame = {**res.columns(), "stop_reason": res.stop_reason}
            inside, exc = envelope_labels(frame, vehicle, r.mu)
            if not isinstance(frame, dict):  # a failed run's frame
                frame = frame.assign(envelope_inside=inside, envelope_exceedance=exc)
            else:
                frame.update(envelope_inside=inside, envelope_exceedance=exc)
            test.update(status=res.status, stop_reason=res.stop_reason or "end", stop_time_s=res.stop_time_s)
        test.update(_run_figures(frame))
        test["lost_control"] = test["stop_reason"] in LOST_CONTROL_REASONS
        files += log_files(out / f"{r.id}.parquet", frame, vehicle, test=test)
        written[r.id] = {k: float(v) if isinstance(v, float) else v for k, v in test.items() if v is not None}
    write_many(files)  # the whole queue's logs with one flush
    return written


# --- the sweep -----------------------------------------------------------------------------------

SETTINGS_FILE = "sweep.json"
UNITS_PER_WORKER = 2  # queues per worker: balance between workers against slots emptying at each queue's end


class SweepFolderError(OutputConflict):
    """A sweep folder made with other settings (or not by a sweep): refused unless forced (exit 2)."""


def sweep_settings(spec: SweepSpec, runs: Sequence[RunSpec]) -> dict[str, Any]:
    """Everything that decides a sweep folder's bytes: the spec (the vehicle as its resolved sidecar's hash, so an
    edited sidecar file counts as other settings), the runs of the grid, and the project version."""
    from velheal import __version__

    spec_d = json.loads(json.dumps(dataclasses.asdict(spec), default=str))
    if not (spec.bank_rad or spec.grade_rad):  # a level sweep's record is what it was before roads could tilt
        del spec_d["bank_rad"], spec_d["grade_rad"]
    vehicle = spec.resolved_vehicle()
    spec_d["vehicle_sidecar_sha256"] = hashlib.sha256(sidecar_text(vehicle).encode()).hexdigest()
    grid_text = json.dumps([r.params() for r in runs], sort_keys=True, default=str)
    return {"velheal_version": __version__, "settings": spec_d, "n_runs": len(runs),
            "runs_sha256": hashlib.sha256(grid_text.encode()).hexdigest()}


def _sweep_outputs(out: Path) -> list[Path]:
    """Files of ``out`` that a sweep writes: ``runs.csv`` and every logged test whose sidecar says 'manifold'."""
    files = [out / "runs.csv"] if (out / "runs.csv").exists() else []
    for p in sorted(out.glob("*.parquet")):
        side = sidecar_path(p)
        try:
            src = tomllib.loads(side.read_text(encoding="utf-8")).get("test", {}).get("source")
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            src = SOURCE  # a damaged sidecar next to a run output: ours
        if src == SOURCE:
            files += [p] + ([side] if side.exists() else [])
    return files


def prepare_folder(out: Path, settings: Mapping[str, Any], force: bool = False) -> None:
    """Check (and record) which settings made ``out``: the same settings resume it; other settings, or sweep
    outputs without a record, are refused (:class:`SweepFolderError`) unless ``force``, which deletes the
    folder's sweep outputs (nothing else) and starts it over. The record is written before any run."""
    record = out / SETTINGS_FILE
    old = None
    if record.exists():
        try:
            old = json.loads(record.read_text(encoding="utf-8"))
            if not isinstance(old, dict) or not isinstance(old.get("settings"), dict):
                raise ValueError("not a settings record")
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            if not force:
                raise SweepFolderError(f"{record}: unreadable sweep settings ({exc}); --force starts the folder "
                                       "over") from None
            old = None
    same = old is not None and {k: old.get(k) for k in ("settings", "n_runs", "runs_sha256")} == \
        {k: settings[k] for k in ("settings", "n_runs", "runs_sha256")}
    if same:
        if old.get("velheal_version") != settings["velheal_version"]:
            warnings.warn(f"{out}: made by velheal {old.get('velheal_version')}, resumed by "
                          f"{settings['velheal_version']}", stacklevel=3)
        return
    ours = _sweep_outputs(out) if out.is_dir() else []
    if (ours or old is not None) and not force:
        if old is None:
            raise SweepFolderError(f"{out}: holds sweep outputs but no {SETTINGS_FILE} (made by an older velheal?); "
                                   "--force starts the folder over")
        diff = sorted(k for k in set(old["settings"]) | set(settings["settings"])
                      if old["settings"].get(k) != settings["settings"].get(k))
        raise SweepFolderError(f"{out}: made with other settings ({', '.join(diff) or 'the runs'} differ); "
                               "use another --out, or --force to start this folder over")
    for f in ours:
        f.unlink()
    out.mkdir(parents=True, exist_ok=True)
    write_text(record, json.dumps(settings, indent=1, sort_keys=True) + "\n")


def _finished(out_dir: Path, run_id: str) -> dict[str, Any] | None:
    """The ``[test]`` table of a finished run, or None when its output is missing, unreadable or incomplete
    (the Parquet footer readable, its row count the sidecar's ``n_samples``, the log columns present)."""
    import pyarrow.parquet as pq

    p = out_dir / f"{run_id}.parquet"
    side = sidecar_path(p)
    if not (p.is_file() and side.is_file()):
        return None
    try:
        test = tomllib.loads(side.read_text(encoding="utf-8")).get("test")
        meta = pq.read_metadata(p)
    except Exception:  # a damaged sidecar (TOML, encoding) or Parquet file (pyarrow raises several types)
        return None
    if not isinstance(test, dict) or not isinstance(test.get("status"), str):
        return None
    n = test.get("n_samples")
    if not isinstance(n, int) or meta.num_rows != n or not set(LOG_COLUMNS) <= set(meta.schema.names):
        return None
    return test


def runs_table(out_dir: str | os.PathLike, runs: Sequence[RunSpec],
               known: Mapping[str, Mapping[str, Any]] | None = None) -> pd.DataFrame:
    """One row per run (``RUNS_COLUMNS``), read from the runs' sidecars; a run without output is 'missing'.
    ``known``: ``[test]`` tables of runs written in this process's sweep (:func:`simulate_batch`), not read again."""
    out = Path(out_dir)
    known = known or {}
    rows = []
    for r in runs:
        t = known[r.id] if r.id in known else _finished(out, r.id)
        if t is not None:
            row = {c: t.get(c, math.nan) for c in RUNS_COLUMNS}
        else:
            row = {c: math.nan for c in RUNS_COLUMNS}
            row.update(r.params(), status="missing", stop_reason="no output")
        row["id"] = r.id
        rows.append(row)
    import pandas as pd

    return pd.DataFrame(rows, columns=list(RUNS_COLUMNS))


def write_runs_csv(out_dir: str | os.PathLike, runs: Sequence[RunSpec],
                   known: Mapping[str, Mapping[str, Any]] | None = None) -> pd.DataFrame:
    """Rebuild ``runs.csv`` from the sidecars (``known``: as in :func:`runs_table`) and write it atomically."""
    table = runs_table(out_dir, runs, known)
    buf = io.StringIO()
    table.to_csv(buf, index=False, lineterminator="\n")
    write_text(Path(out_dir) / "runs.csv", buf.getvalue())
    return table


def run_sweep(spec: SweepSpec = SweepSpec(), out_dir: str | os.PathLike = "sweep", workers: int = 2,
              scheduler: Any = None, progress: bool = True, runs: Sequence[RunSpec] | None = None,
              force: bool = False, timing: dict[str, float] | None = None, executor: Any = None) -> pd.DataFrame:
    """Run the sweep into ``out_dir`` and return the runs table (also written as ``out_dir/runs.csv``).

    The unit of work is a queue of runs simulated through a refilling batch of ``spec.batch_size`` vehicles in
    one MuJoCo model (a slot whose run is over takes the next run), sent to a local process pool (``workers``)
    or to the Dask cluster at ``scheduler`` (executor.py); the runs are dealt into ``UNITS_PER_WORKER`` queues
    per worker of similar length (``work_units``). Each worker writes its runs' outputs atomically. Resume:
    started again with the same arguments, only the runs without output are simulated and written; a run's
    bytes do not depend on its queue, slot or neighbours, so this gives the same bytes as an uninterrupted
    sweep. ``executor``: an executor of ``open_executor(workers, scheduler)`` already open (the command line
    starts its workers before it imports this module). ``runs.csv`` is rebuilt from the sidecars at the end. A run that diverges is written with status
    'failed' and its reason; a queue whose worker died leaves its runs 'missing' (a rerun retries them); the
    sweep goes on either way. ``runs`` replaces ``grid(spec)`` (tests, partial sweeps). ``timing`` (a dict),
    if given, receives ``vehicle_s`` (simulated in this call), ``wall_s`` and ``runs_simulated``.

    The folder records its settings and the project version (``sweep.json``, :func:`prepare_folder`): a rerun
    with other settings is refused unless ``force``. A finished run is one whose output verifies
    (:func:`_finished`); a damaged one is redone. The executor is opened (a scheduler reached) before anything
    is written.
    """
    import time

    from tqdm.auto import tqdm

    from .executor import open_executor, run_all, start_workers, warm_simulator

    started = time.perf_counter()
    out = Path(out_dir)
    errors: list[str] = []
    opened = open_executor(workers, scheduler) if executor is None else contextlib.nullcontext(executor)
    with opened as ex:  # a scheduler is reached (or refused) first
        # the workers start while the grid is built; with no compiled loop on disk, one worker compiles it
        # (and says so, once) before the others load it from the cache
        if scheduler is None:
            warm, _ = start_workers(ex, workers)
        else:  # a cluster's worker loads the loop from its own disk cache, or compiles it there
            warm = [ex.submit(warm_simulator)]
        runs = list(grid(spec) if runs is None else runs)
        settings = sweep_settings(spec, runs)
        vehicle, driver = spec.resolved_vehicle(), spec.driver()
        prepare_folder(out, settings, force)
        missing = [r for r in runs if _finished(out, r.id) is None]
        payloads = [(vehicle, driver, spec.stops, unit, str(out), [r.id for r in unit], spec.batch_size,
                     (spec.bank_rad, spec.grade_rad))
                    for unit in work_units(missing, UNITS_PER_WORKER * max(1, workers))]
        for f in warm:
            f.result()
        n_todo = sum(len(p[5]) for p in payloads)
        written: dict[str, dict[str, Any]] = {}
        with tqdm(total=n_todo, unit="run", desc="sweep", disable=not progress) as bar:
            def done(i, result, error):
                if error is not None:
                    errors.append(f"queue {i}: {type(error).__name__}: {error}")
                else:
                    written.update(result)
                bar.update(len(payloads[i][5]))

            if payloads:
                run_all(ex, simulate_batch, payloads, done)
    table = write_runs_csv(out, runs, written)
    if timing is not None:
        simulated = table[table["id"].isin({r.id for r in missing})]
        import pandas as pd

        timing.update(vehicle_s=float(pd.to_numeric(simulated["n_samples"], errors="coerce").fillna(0).sum()
                                      * SAMPLE_DT_S),
                      wall_s=time.perf_counter() - started, runs_simulated=len(missing))
    if errors:
        warnings.warn("sweep: queues without output (rerun to retry): " + "; ".join(errors), stacklevel=2)
    return table


# --- summaries -----------------------------------------------------------------------------------

def envelope_share_table(runs: pd.DataFrame) -> pd.DataFrame:
    """Per (maneuver, speed_kph, mu): runs simulated, runs that left the envelope (max exceedance > 0), share."""
    import pandas as pd

    ok = runs[runs["status"].isin(["ok", "stopped"])].copy()
    ok["left"] = ok["max_exceedance"].astype(float) > 0.0
    g = ok.groupby(["maneuver", "speed_kph", "mu"], sort=True)["left"]
    return pd.DataFrame({"n_runs": g.size(), "n_left": g.sum().astype(int), "share_left": g.mean()}).reset_index()


def lost_control_table(runs: pd.DataFrame) -> pd.DataFrame:
    """Per (maneuver, mu): runs simulated and runs ended by a loss-of-control stop (|vy|, |r| or wheel lift)."""
    import pandas as pd

    ok = runs[runs["status"].isin(["ok", "stopped"])].copy()
    ok["lost"] = ok["stop_reason"].isin(LOST_CONTROL_REASONS)
    g = ok.groupby(["maneuver", "mu"], sort=True)["lost"]
    return pd.DataFrame({"n_runs": g.size(), "n_lost_control": g.sum().astype(int),
                         "share_lost_control": g.mean()}).reset_index()


__all__ = [
    "AIT",
    "FLICK",
    "RUNS_COLUMNS",
    "RunSpec",
    "SweepFolderError",
    "SweepSpec",
    "expected_duration_s",
    "envelope_labels",
    "envelope_share_table",
    "grid",
    "limit_swa_deg",
    "lost_control_table",
    "run_sweep",
    "runs_table",
    "simulate_batch",
    "sweep_settings",
    "work_units",
    "write_runs_csv",
]
