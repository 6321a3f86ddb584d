"""``velheal calibrate``: fit the simulator's car to its logs and write the calibrated sidecar (CONTRACT.md 1).

The output is the prior car's sidecar with the fitted values in ``[simulator]`` (a fitted one of the eight
numbers, e.g. the yaw inertia, in its top-level place: ``[simulator]`` never repeats them) and a
``[calibration]`` table: logs and channels used, per candidate parameter its value, sigma, whether it
was identifiable, its prior (friction also the lower bound the logs prove), and the residual RMS per channel
before and after. Nothing in it depends on the clock or on a log's ``vy``: same inputs, same bytes.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import tomli_w

from velheal.atomic import write_bytes
from velheal.estimator.metrics import kinematic_residual
from velheal.models.logio import data_root, load_vehicle, read_log
from velheal.models.vehicle import SIDECAR_FIELDS, Vehicle
from velheal.sim.calibrate import (FRICTION, HELD_BY_DEFAULT, RESTRICTED_FITS, USED_COLUMNS, Calibration,
                                   CalibrationError, calibrate)

# How the fit is chosen: "kinematic" (default) fits with every candidate free and with each of RESTRICTED_FITS
# held, and keeps the car whose replayed vy best obeys the log's own kinematics; "cost" the same fits, the lowest
# least-squares cost; "single" one fit with every candidate free.
SELECT = ("kinematic", "cost", "single")


def replay_kinematic_residual(pairs: Sequence[tuple[pd.DataFrame, pd.DataFrame]]) -> float:
    """RMS (m/s) over every log's 1 s windows of the replay's change of vy less the log's own
    integral of a_y - r v_x (``estimator.metrics.kinematic_residual``): how far the car's replayed lateral
    velocity is from what the measured car's IMU says its lateral velocity did. Never reads the log's vy."""
    sq, count = 0.0, 0
    for log, sim in pairs:
        n = len(log)
        t = log["t"].to_numpy(float)
        e = kinematic_residual(sim["vy"].to_numpy(float)[:n], log["ay"].to_numpy(float),
                               log["yaw_rate"].to_numpy(float), log["vx"].to_numpy(float),
                               dt_s=float(np.median(np.diff(t))))
        e = e[np.isfinite(e)]
        sq += float(np.dot(e, e))
        count += len(e)
    return math.sqrt(sq / count) if count else math.inf


def _round(x: float, digits: int = 6) -> float:
    """``x`` to ``digits`` significant digits (a calibrated value does not carry more)."""
    if x == 0 or not math.isfinite(x):
        return float(x)
    return float(f"{x:.{digits}g}")


def _source_doc(source: str) -> dict[str, Any]:
    """The prior car's sidecar as a TOML document (a sidecar path or a preset), without its ``[test]``."""
    p = Path(source)
    if not (p.suffix == ".toml" and p.is_file()):
        key = source.strip().lower().replace(" ", "_").replace("-", "_")
        p = data_root() / "vehicles" / f"{key}.vehicle.toml"
    doc = tomllib.loads(p.read_text(encoding="utf-8"))
    doc.pop("test", None)
    doc.pop("calibration", None)
    return doc


def calibrated_sidecar(cal: Calibration, prior: Vehicle, source_doc: dict[str, Any]) -> dict[str, Any]:
    """The calibrated sidecar document: the prior's file, fitted values in ``[simulator]``, ``[calibration]``."""
    doc = {k: v for k, v in source_doc.items() if k != "simulator"}
    doc.update(prior.sidecar())
    sim = {k: v for k, v in prior._overrides.items() if v is not None}
    params: dict[str, Any] = {}
    for p in cal.parameters:
        entry: dict[str, Any] = {"value": _round(p.value), "identifiable": p.identifiable, "prior": _round(p.prior)}
        if p.sigma is not None:
            entry["sigma"] = _round(p.sigma, 3)
        if p.lower_bound is not None:
            entry["lower_bound"] = _round(p.lower_bound, 3)
        if p.reason:
            entry["reason"] = p.reason
        params[p.key] = entry
        if p.identifiable and p.key in SIDECAR_FIELDS:  # one of the eight numbers: fitted in place
            doc[p.key] = _round(p.value)
        elif p.identifiable or (p.key != FRICTION and p.value != p.prior):
            sim[p.key] = _round(p.value)  # fitted, or raised to what the logs prove (drive and brake limits)
    if sim:
        doc["simulator"] = sim
    doc["calibration"] = {
        "logs": list(cal.logs),
        "channels": list(cal.channels),
        "replays": cal.n_replays,
        "failed_replays": cal.failed_replays,
        **({"fits": [{"held": f.held, "cost": _round(f.cost, 6), "fitted": list(f.fitted),
                      **({} if math.isnan(f.score) else {"replay_kinematic_residual_mps": _round(f.score, 4)})}
                     for f in cal.fits]} if cal.fits else {}),
        **({"notes": list(cal.notes)} if cal.notes else {}),
        "parameters": params,
        "residuals": {c: {"before": _round(cal.residuals_before[c], 4), "after": _round(cal.residuals_after[c], 4)}
                      for c in cal.channels},
    }
    return doc


def run_calibration(logs: Sequence[Path], vehicle: str, out: Path, *, mu: float | None = None,
                    hold: Sequence[str] = HELD_BY_DEFAULT, max_nfev: int = 20,
                    progress: bool = True, threads: int = 1, at_bound: str = "keep",
                    select: str = "kinematic") -> Calibration:
    """Read and validate every log, calibrate, write ``out`` atomically; returns the ``Calibration``.

    ``select``: one of ``SELECT``, how the fit kept is chosen."""
    if select not in SELECT:
        raise CalibrationError(f"select must be one of {', '.join(SELECT)}, got {select!r}", "select")
    if out.exists() and out.is_dir():
        raise CalibrationError(f"{out}: --out must be a file (CAR.vehicle.toml), a folder is in the way", "out")
    if not out.name.endswith(".toml"):
        raise CalibrationError(f"{out}: --out must be a .vehicle.toml file", "out")
    prior = load_vehicle(vehicle)
    source = _source_doc(vehicle)
    tests = [read_log(Path(p), require=USED_COLUMNS) for p in logs]  # every check before any work
    say = (lambda s: print(s, flush=True)) if progress else None
    cal = calibrate(tests, prior, mu=mu, hold=hold, max_nfev=max_nfev, progress=say, threads=threads,
                    at_bound=at_bound, restricted=() if select == "single" else RESTRICTED_FITS,
                    score=replay_kinematic_residual if select == "kinematic" else None)
    doc = calibrated_sidecar(cal, prior, source)
    text = tomli_w.dumps(doc)
    # the file must read back as a car (a value out of its bounds is refused here, before anything is written)
    Vehicle.from_mapping({**{k: doc[k] for k in ("name", *SIDECAR_FIELDS)}, **doc.get("simulator", {})})
    write_bytes(out, text.encode("utf-8"))
    return cal


__all__ = ["FRICTION", "SELECT", "calibrated_sidecar", "replay_kinematic_residual", "run_calibration"]
