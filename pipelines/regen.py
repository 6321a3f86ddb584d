"""``velheal regen``: read and validate a logged test, regenerate it at several frictions, write the logs."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from velheal.atomic import file_sha256, write_many
from velheal.models.logio import REGEN_COLUMNS, LogError, LoggedTest, log_files, read_log
from velheal.models.vehicle import Vehicle
from velheal.sim.regen import regenerate as simulate_regen
from velheal.sim.runs import StopConditions

if TYPE_CHECKING:
    from concurrent.futures import Executor


def regen_name(stem: str, mu: float) -> str:
    return f"{stem}_mu{mu:g}.parquet"


MIN_REGEN_SAMPLES = 2  # a regeneration that stops before its second sample is no logged test


DEFAULT_MUS = (0.3, 0.5, 0.7, 0.9)  # the thesis's regeneration frictions (6.3)


MIN_PROVEN_MU = 0.1  # a log whose friction circle use stays below this proves nothing about its road

# An identifiable calibrated friction: regenerate close to it and mostly below it. The replay fit's friction
# came out 0-18 % above the road's on the development logs (a flick at mu 0.6: 0.707; low-speed harsh steering
# at 0.3: 0.311), and rows at frictions far from the car's put other vy beside the same inputs. Chosen on the
# development logs (tools.dev_logs, never shipped or scored; benchmarks/results/regen_spread.md) against 0.8-1.1
# times it, on the two whose friction the calibration identifies, NW and GPR: RMSE ratio geometric mean 0.875
# (the flick 0.72 and 0.81, the low-speed test 0.95 and 1.06). One friction alone heals 5x less.
CALIBRATED_MU_FACTORS = (0.9, 0.95, 1.0, 1.05)


def regen_frictions(calibration: Mapping[str, Any] | None, *,
                    proven_mu: float | None = None) -> tuple[list[float], str]:
    """The frictions to regenerate at when none are given, and why: around an identifiable calibrated friction
    mu (:data:`CALIBRATED_MU_FACTORS` times it), from the lower bound a calibration proved upward (+0, 0.1, 0.2, 0.3), from
    ``proven_mu`` upward in the same steps (the friction the log itself proves, ``--mu-from-log``), else the
    thesis's 0.3, 0.5, 0.7, 0.9. ``calibration``: the ``[calibration]`` table of a calibrated sidecar."""
    entry = ((calibration or {}).get("parameters") or {}).get("mu") or {}
    value, bound = entry.get("value"), entry.get("lower_bound")
    if entry.get("identifiable") and isinstance(value, (int, float)) and value > 0:
        mus = [round(min(max(k * float(value), 0.05), 2.0), 3) for k in CALIBRATED_MU_FACTORS]
        return list(dict.fromkeys(mus)), f"around the calibrated friction {float(value):.3g}"
    upward = lambda b: list(dict.fromkeys(round(min(float(b) + d, 2.0), 3) for d in (0.0, 0.1, 0.2, 0.3)))
    if isinstance(bound, (int, float)) and bound > 0:
        return upward(bound), f"from the friction the calibration proved, {float(bound):.3g}, upward"
    if proven_mu is not None and proven_mu >= MIN_PROVEN_MU:
        return upward(proven_mu), (f"from the friction the log proves (its peak use of the friction circle), "
                                   f"{proven_mu:.3g}, upward")
    return list(DEFAULT_MUS), "the thesis's frictions (no calibrated friction)"


def regenerate(log: Path, mus: Iterable[float], out_dir: Path, stops: bool = True,
               progress: bool = True, trust_log: bool = False, vehicle: Vehicle | None = None,
               executor: Executor | None = None, threads: int = 1) -> list[Path]:
    """Write ``<stem>_mu<mu>.parquet`` (+ sidecar) per friction into ``out_dir``; returns the paths.

    ``vehicle`` (e.g. a calibrated car) replaces the log's own sidecar car. ``executor``: where the simulation
    runs (``sim.regen.regenerate``; default: in this process), in ``threads`` threads. A regeneration that stops
    at its start (fewer than 2 samples) is a ``LogError`` naming the friction and the stop reason, raised before any
    file is written."""
    mus = list(dict.fromkeys(float(m) for m in mus))
    test = read_log(log, require=REGEN_COLUMNS, trust_log=trust_log)  # every check before anything is written
    if vehicle is not None:
        test = LoggedTest(test.frame, vehicle, test.test, test.metadata, test.path)
    if progress:
        print(f"regen {log.name}: {len(test.frame)} samples, {test.vehicle.name}, mu {mus}", flush=True)
    results = simulate_regen(test, mus, StopConditions() if stops else StopConditions.none(), executor=executor,
                             threads=threads)
    for mu, res in zip(mus, results):
        if len(res.frame) < MIN_REGEN_SAMPLES:
            raise LogError(log, f"the regeneration at mu {mu:g} stopped at t = {res.stop_time_s:g} s "
                                f"({res.stop_reason or res.status}) with {len(res.frame)} samples: nothing written "
                                "(is vx in m/s? --no-stop disables the stop conditions)")
    digest = file_sha256(log)
    paths, files = [], []
    for mu, res in zip(mus, results):
        path = out_dir / regen_name(test.name, mu)
        meta = {"maneuver": f"regeneration of {test.name}", "mu": mu, "source": "regen",
                "source_log": log.name, "source_sha256": digest, "status": res.status,
                "stop_reason": res.stop_reason}
        if res.stop_reason:
            meta["stop_time_s"] = res.stop_time_s
        files += log_files(path, res.frame, test.vehicle, test=meta)
        paths.append(path)
    write_many(files)  # every friction's log with one flush
    for mu, res, path in zip(mus, results, paths):
        if progress:
            end = f"stopped at {res.stop_time_s:.2f} s ({res.stop_reason})" if res.stop_reason else "complete"
            print(f"  mu {mu:g}: {len(res.frame)} samples, {end} -> {path}", flush=True)
    return paths
