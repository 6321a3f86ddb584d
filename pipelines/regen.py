"""``velheal regen``: read and validate a logged test, regenerate it at several frictions, write the logs."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from velheal.estimator.store import file_sha256
from velheal.models.logio import REGEN_COLUMNS, LoggedTest, read_log, write_log
from velheal.models.vehicle import Vehicle
from velheal.sim.regen import regenerate as simulate_regen
from velheal.sim.simulator import StopConditions


def regen_name(stem: str, mu: float) -> str:
    return f"{stem}_mu{mu:g}.parquet"


def regenerate(log: Path, mus: Iterable[float], out_dir: Path, stops: bool = True,
               progress: bool = True, vehicle: Vehicle | None = None) -> list[Path]:
    """Write ``<stem>_mu<mu>.parquet`` (+ sidecar) per friction into ``out_dir``; returns the paths.

    ``vehicle`` (e.g. a calibrated car) replaces the log's own sidecar car.
    """
    mus = list(dict.fromkeys(float(m) for m in mus))
    test = read_log(log, require=REGEN_COLUMNS)  # every check before anything is written
    if vehicle is not None:
        test = LoggedTest(test.frame, vehicle, test.test, test.metadata, test.path)
    if progress:
        print(f"regen {log.name}: {len(test.frame)} samples, {test.vehicle.name}, mu {mus}", flush=True)
    results = simulate_regen(test, mus, StopConditions() if stops else StopConditions.none())
    digest = file_sha256(log)
    paths = []
    for mu, res in zip(mus, results):
        path = out_dir / regen_name(test.name, mu)
        meta = {"maneuver": f"regeneration of {test.name}", "mu": mu, "source": "regen",
                "source_log": log.name, "source_sha256": digest, "status": res.status,
                "stop_reason": res.stop_reason}
        if res.stop_reason:
            meta["stop_time_s"] = res.stop_time_s
        write_log(path, res.frame, test.vehicle, test=meta)
        paths.append(path)
        if progress:
            end = f"stopped at {res.stop_time_s:.2f} s ({res.stop_reason})" if res.stop_reason else "complete"
            print(f"  mu {mu:g}: {len(res.frame)} samples, {end} -> {path}", flush=True)
    return paths
