"""Reference stores from simulations and logged tests: the base store, and healed stores (thesis 3.5, 6.3, 6.4).

``build_reference`` simulates the base library (``healing.library``), turns every run into store rows
(features of both targets, true targets, provenance), reduces them with the K-means rule and writes the store.
``heal`` merges the rows of regenerated or manifold logs into a new store. How the additions are reduced
decides whether healing works (FIELD-NOTES): the thesis reduces the merged set, which drowns a few hundred
regenerated rows among tens of thousands of base rows; the default mode ``"separate"`` reduces the base and
the additions each on their own, so the additions keep their weight near the test. ``"thesis"`` is the
published rule, and ``reduce_again`` is the thesis's second reduction of an already merged store.
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd

from velheal.estimator.store import TARGETS, ReferenceStore, file_sha256
from velheal.models.logio import LogError, LoggedTest, read_log, read_sidecar, sidecar_path
from velheal.models.sensors import SensorNoise, apply_sensor_noise
from velheal.models.vehicle import Vehicle
from velheal.sim.simulator import Run, simulate

from .admission import AdmissionSettings, admit
from .consistency import CheckSettings, check_additions
from .constants import vehicle_constants
from .executor import process_pool, start_workers
from .library import LibrarySpec, library_runs
from .reduction import ReductionSettings, normalise, reduce

HEAL_MODES = ("separate", "thesis")
BATCH = 8  # vehicles simulated at once per worker (slots of a refilling batch)


def noise_seed(test: str, seed: int) -> int:
    """Seed of one test's sensor noise: a stable function of its name and the build's seed."""
    return int.from_bytes(hashlib.sha256(f"{seed}:{test}".encode()).digest()[:4], "little")


def rows_of_frame(frame: pd.DataFrame, vehicle: Vehicle, test: str, source: str, mu: float | None,
                  noise: SensorNoise | None = None, seed: int = 0) -> pd.DataFrame:
    """Store rows of one logged test. ``noise``: the measured channels are corrupted first (seeded by the
    test's name, :func:`noise_seed`), so the features see what a car's sensors give while the targets and the
    previous-v_y feature stay the truth."""
    if noise is not None and len(frame) >= 2:
        frame = apply_sensor_noise(frame, noise, noise_seed(test, seed), wheel_radius_m=vehicle.wheel_radius_m)
    return ReferenceStore.rows_of(frame, vehicle_constants(vehicle), test=test, source=source, mu=mu)


def _simulate_rows(runs: Sequence[Run], noise: SensorNoise | None = None, seed: int = 0) -> list[pd.DataFrame]:
    out = []
    for res in simulate(list(runs), slots=BATCH):
        if res.failed or len(res.frame) < 8:
            continue
        out.append(rows_of_frame(res.frame, res.run.vehicle, res.run.name, "original", res.run.road.nominal_mu,
                                 noise, seed))
    return out


def _units(runs: Sequence[Run]) -> list[list[Run]]:
    """The runs cut where the vehicle or the road changes: one queue each, through ``BATCH`` refilling slots
    (rows come out in the order of ``runs`` whatever the cut: a run's bytes do not depend on its neighbours)."""
    units: list[list[Run]] = []
    for r in runs:
        if units and (units[-1][0].vehicle, units[-1][0].road) == (r.vehicle, r.road):
            units[-1].append(r)
        else:
            units.append([r])
    return units


def _map_batches(fn: Callable, batches: list, workers: int, progress: bool, label: str,
                 warm_estimators: bool = False) -> list:
    """``fn`` of every batch, in order; on ``workers`` processes started by :func:`executor.start_workers` (one
    compiles the step loop when none is cached; ``warm_estimators``: another compiles the estimators' kernels
    meanwhile)."""
    from tqdm import tqdm

    bar = tqdm(total=len(batches), desc=label, unit="batch", disable=not progress)
    results = []
    if workers <= 1:
        for b in batches:
            results.append(fn(b))
            bar.update()
    else:
        with process_pool(workers) as pool:
            first, later = start_workers(pool, workers, estimators=warm_estimators)
            for f in first:
                f.result()
            for r in pool.map(fn, batches):
                results.append(r)
                bar.update()
            for f in later:
                try:
                    f.result()
                except Exception as exc:  # only speed is lost: the kernels compile when first used
                    warnings.warn(f"warming the estimators failed ({type(exc).__name__}: {exc}); they compile "
                                  "when first used", stacklevel=2)
    bar.close()
    return results


def reduction_columns(store_like: ReferenceStore | pd.DataFrame) -> list[str]:
    """The space the reduction clusters in: every feature column of the store and both targets."""
    from velheal.estimator.features import store_columns
    from velheal.estimator.store import DEFAULT_STORE_SETS

    return [*store_columns(DEFAULT_STORE_SETS), *TARGETS]


def reduce_rows(rows: pd.DataFrame, settings: ReductionSettings) -> pd.DataFrame:
    """K-means reduction (thesis 3.5.1) of store rows in their min–max normalised feature and target space.

    Memory: the rows, one (n, d) float64 array of the normalised columns (reduced in place, freed before the
    kept rows are copied out) and the kept rows."""
    if len(rows) == 0:
        return rows
    x, _ = normalise(rows, reduction_columns(rows))
    keep = reduce(x, settings, overwrite_x=True)
    del x
    return rows.iloc[keep].reset_index(drop=True)


@dataclass(frozen=True)
class BuildReport:
    runs: int
    rows_before: int
    rows_after: int
    path: Path


def build_reference(out: Path, spec: LibrarySpec = LibrarySpec(), reduction: ReductionSettings = ReductionSettings(),
                    workers: int = 2, progress: bool = True, figure: Path | None = None,
                    warm_estimators: bool = False) -> BuildReport:
    """Simulate the base library, reduce it, and write the base store at ``out`` (deterministic).

    ``figure``: also draw the reduction (original vs reduced vy over road-wheel angle, thesis Figure 3.1).
    ``warm_estimators``: with no compiled estimator kernels on disk, one worker compiles them while the other
    starts simulating (a pipeline that estimates next, such as the demo, then loads them)."""
    runs = library_runs(spec)
    batches = _units(runs)
    fn = partial(_simulate_rows, noise=spec.sensor_noise, seed=spec.seed)
    parts = [p for chunk in _map_batches(fn, batches, workers, progress, "base library", warm_estimators)
             for p in chunk]
    rows = pd.concat(parts, ignore_index=True)
    reduced = reduce_rows(rows, reduction)
    if figure is not None:
        from .figures import reduction_figure

        reduction_figure(rows, reduced, figure, vy="vy", angle="delta",
                         title=f"base library: {len(rows)} rows reduced to {len(reduced)}")
    inputs = [{"path": "healing.library", "sha256": _spec_digest(spec, reduction), "rows": len(rows),
               "runs": len(runs)}]
    store = ReferenceStore.from_rows(reduced, rows_before=len(rows), inputs=inputs)
    store.write(out)
    return BuildReport(len(runs), len(rows), len(reduced), out)


def _spec_digest(*specs) -> str:
    return hashlib.sha256(repr(specs).encode()).hexdigest()


# --- healing ---------------------------------------------------------------------------------

def addition_logs(folder: Path) -> list[Path]:
    """Logged tests in an ``--add`` folder (regen or sweep output), sorted by name."""
    if not folder.is_dir():
        raise LogError(folder, "--add must be a folder of logged tests")
    logs = sorted(p for p in folder.glob("*.parquet") if not p.name.startswith("."))
    if not logs:
        raise LogError(folder, "holds no logged tests (*.parquet)")
    return logs


def _source_of(test: LoggedTest) -> str:
    src = str(test.test.get("source", "")).lower()
    return src if src in ("regen", "manifold") else "regen"


def addition_rows(folders: Iterable[Path], noise: SensorNoise | None = None, seed: int = 0, *,
                  trust_log: bool = False) -> tuple[pd.DataFrame, list[dict]]:
    """Store rows of every logged test in ``folders`` (each validated first) and their input records;
    ``noise`` as in :func:`rows_of_frame`."""
    tests = []
    for folder in folders:
        for path in addition_logs(Path(folder)):
            if read_sidecar(sidecar_path(path))[1].get("status") == "failed":
                continue  # a diverged run is recorded by its sweep, not merged
            tests.append(read_log(path, require=("t", "swa", "omega_fl", "omega_fr", "omega_rl", "omega_rr",
                                                 "ax", "ay", "yaw_rate", "vx", "vy"), trust_log=trust_log))
    parts, inputs = [], []
    for t in tests:
        if len(t.frame) < 8:
            continue
        parts.append(rows_of_frame(t.frame, t.vehicle, t.name, _source_of(t), t.mu, noise, seed))
        inputs.append({"path": str(t.path), "sha256": file_sha256(t.path), "rows": len(t.frame)})
    if not parts:
        raise LogError(", ".join(map(str, folders)), "no usable logged tests to add")
    return pd.concat(parts, ignore_index=True), inputs


MAX_ADDED_SHARE = 0.2


def cap_additions(added: pd.DataFrame, n_base: int, share: float, seed: int) -> pd.DataFrame:
    """At most ``share * n_base`` addition rows (a seeded random subset, order kept).

    A manifold sweep yields as many rows as the whole base library (146 000 raw rows for the default grid);
    merged whole, its steady near-limit cornering on low friction outvotes the base in mild tests (demo:
    NW on a 70 kph step steer 0.024 -> 0.233 m/s). Capped at 20 % of the base it still heals the flick
    (0.787 -> 0.042, the README's demo table) and costs the mild cases less (0.024 -> 0.137); regenerated
    tests (a few thousand rows) are below the cap and kept whole.
    """
    limit = int(share * n_base)
    if share <= 0 or len(added) <= limit:
        return added
    rng = np.random.default_rng(seed)
    return added.iloc[np.sort(rng.choice(len(added), size=limit, replace=False))].reset_index(drop=True)


def _by_source(rows: pd.DataFrame) -> dict[str, int]:
    return {str(k): int(v) for k, v in rows["source"].value_counts().sort_index().items()} if len(rows) else {}


@dataclass(frozen=True)
class AdmissionReport:
    """What became of the generated rows, per source (``regen``, ``manifold``): ``rows`` read from the logs,
    ``removed_by_reduction`` (K-means), ``refused_dense`` (the base store is dense around them),
    ``refused_by_cap`` (over ``max_added_share`` of the base), ``refused_by_check`` (they made the car's own
    logs less consistent with their kinematics, :mod:`healing.consistency`), ``admitted``; the five last add up
    to ``rows``. ``threshold_d_k``: the density distance an admitted row had to exceed (NaN when every row is
    admitted). ``check``: the kinematic check's logs, settings and residuals (None without check logs)."""

    rows: dict[str, int]
    removed_by_reduction: dict[str, int]
    refused_dense: dict[str, int]
    refused_by_cap: dict[str, int]
    admitted: dict[str, int]
    threshold_d_k: float
    settings: dict
    refused_by_check: dict[str, int] = field(default_factory=dict)
    check: dict | None = None

    def as_dict(self) -> dict:
        return {"rows": self.rows, "removed_by_reduction": self.removed_by_reduction,
                "refused_dense": self.refused_dense, "refused_by_cap": self.refused_by_cap,
                "refused_by_check": self.refused_by_check, "admitted": self.admitted,
                "threshold_d_k": None if self.threshold_d_k != self.threshold_d_k else self.threshold_d_k,
                "settings": self.settings, "check": self.check}

    def lines(self) -> list[str]:
        """One line per source, for the terminal."""
        out = []
        for src in sorted(self.rows):
            out.append(f"{src}: {self.rows[src]} rows read, {self.removed_by_reduction.get(src, 0)} removed by "
                       f"the K-means reduction, {self.refused_dense.get(src, 0)} refused where the base store is "
                       f"dense, {self.refused_by_cap.get(src, 0)} refused by the cap, "
                       + (f"{self.refused_by_check.get(src, 0)} refused by the kinematic check, "
                          if self.check is not None else "")
                       + f"{self.admitted.get(src, 0)} admitted")
        if self.check is not None:
            tol = self.check["tolerance"]
            for log, base in self.check["residual_base_mps"].items():
                each = ", ".join(f"{s} {d[log]:.3f}{' (refused)' if s in self.check['refused_sources'] else ''}"
                                 for s, d in self.check["residual_with_source_mps"].items())
                out.append(f"kinematic check on {log}: NW's residual {base:.3f} m/s on the base store; with "
                           f"{each} (a source is refused above {tol:g}x the base)")
        return out


def _minus(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: a.get(k, 0) - b.get(k, 0) for k in a}


def heal(reference: Path, add: Sequence[Path], out: Path, mode: str = "separate", reduce_again: bool = False,
         reduction: ReductionSettings = ReductionSettings(),
         max_added_share: float = MAX_ADDED_SHARE, sensor_noise: SensorNoise | None = None,
         seed: int = 0, trust_log: bool = False, admission: AdmissionSettings = AdmissionSettings(),
         check_logs: Sequence[LoggedTest] = (), check: CheckSettings = CheckSettings()) -> ReferenceStore:
    """Write a healed store at ``out``: the base rows plus the additions' rows; the inputs are never modified.

    ``separate`` (default): the additions are reduced on their own, admitted only where the base store is
    sparse for them (``admission``, :mod:`healing.admission`; rule ``all`` admits every row), capped at
    ``max_added_share`` of the base rows (``cap_additions``), then appended to the base unchanged. ``thesis``:
    base and additions are merged and the merged set is reduced (no admission rule, as published).
    ``reduce_again``: one more reduction of the result (thesis). ``sensor_noise``: the additions' measured
    channels are corrupted (seeded, :func:`rows_of_frame`). Measured in the demo setting: noise on the base
    library and the additions changed NW by -0.01..+0.12 m/s and made recursive GPR worse on several tests, so
    it is off by default. ``check_logs``: logged tests of the car the store is healed for (measured channels
    only, their ``vy`` never read); a source whose rows, left after admission and cap, make one of them less
    consistent with its kinematics is refused whole (``check``, :func:`~velheal.healing.consistency.check_additions`;
    separate mode only). The store's manifest records what became of the generated rows (:class:`AdmissionReport`, also
    ``store.admission``).
    """
    if mode not in HEAL_MODES:
        raise ValueError(f"heal mode must be one of {HEAL_MODES}, got {mode!r}")
    if check_logs and mode != "separate":
        raise ValueError("the kinematic check (check logs) needs heal mode 'separate'")
    base = ReferenceStore.load(reference)
    base_input = {"path": str(reference), "sha256": base.manifest.get("content", {}), "rows": len(base),
                  "role": "reference"}
    added, inputs = addition_rows(add, sensor_noise, seed, trust_log=trust_log)
    base_rows = base.table
    rows_before = int(base.manifest.get("rows_before_reduction", len(base_rows))) + len(added)
    read = _by_source(added)
    if mode == "thesis":
        merged = pd.concat([base_rows, added], ignore_index=True)
        del base, base_rows  # the base store's table and values are not needed once merged (memory at 10^7 rows)
        merged = reduce_rows(merged, reduction)
        kept_all = merged[merged["source"] != "original"]
        report = AdmissionReport(read, _minus(read, _by_source(kept_all)), {}, {}, _by_source(kept_all),
                                 float("nan"), {"rule": "thesis merge"})
    else:
        reduced = reduce_rows(added, reduction)
        verdict = admit(base, reduced, admission)
        sparse = reduced[verdict.admitted].reset_index(drop=True)
        capped = cap_additions(sparse, len(base_rows), max_added_share, reduction.seed)
        kept, check_record = capped, None
        if check_logs:
            checked = check_additions(base, capped, check_logs, check)
            kept = capped[checked.kept].reset_index(drop=True)
            check_record = {"logs": [t.name for t in check_logs], **check.as_dict(), **checked.as_dict()}
        merged = pd.concat([base_rows, kept], ignore_index=True)
        del base, base_rows
        report = AdmissionReport(read, _minus(read, _by_source(reduced)), _minus(_by_source(reduced),
                                 _by_source(sparse)), _minus(_by_source(sparse), _by_source(capped)),
                                 _by_source(kept), verdict.threshold, admission.as_dict(),
                                 _minus(_by_source(capped), _by_source(kept)) if check_logs else {}, check_record)
    if reduce_again:
        merged = reduce_rows(merged, reduction)
    store = ReferenceStore.from_rows(merged, rows_before=rows_before,
                                     inputs=[base_input, *inputs,
                                             {"heal_mode": mode, "reduce_again": bool(reduce_again),
                                              "max_added_share": max_added_share,
                                              "sensor_noise": None if sensor_noise is None else
                                              {"seed": seed, **sensor_noise.as_dict()},
                                              "admission": report.as_dict()}])
    store.write(out)
    store.admission = report
    return store


__all__ = [
    "HEAL_MODES",
    "AdmissionReport",
    "BuildReport",
    "addition_rows",
    "build_reference",
    "heal",
    "reduce_rows",
    "rows_of_frame",
]
