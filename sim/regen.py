"""Regeneration of a logged test (thesis section 6.3.1): its swa applied directly, its vx tracked by the PID."""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from velheal.models.logformat import TILT_COLUMNS

from .maneuvers import replay
from .runs import DriverSettings, Road, Run, SimResult, StopConditions

if TYPE_CHECKING:
    from concurrent.futures import Executor

    import pandas as pd

    from velheal.models.logio import LoggedTest


def logged_road(frame: pd.DataFrame, mu: float) -> Road:
    """The road of a logged test at friction ``mu``: its bank and grade (the optional ``bank_rad``, ``grade_rad``
    columns, sample by sample from the log's first time stamp; absent or zero: level)."""
    t = frame["t"].to_numpy(dtype=float)
    zeros = np.zeros(len(frame))
    bank, grade = (frame[c].to_numpy(dtype=float) if c in frame.columns else zeros for c in TILT_COLUMNS)
    tilt = () if not (bank.any() or grade.any()) else tuple(zip((t - t[0]).tolist(), bank.tolist(), grade.tolist()))
    return Road(Road.uniform(float(mu)).schedule, tilt)


def regen_runs(test: LoggedTest, mus: Iterable[float], stops: StopConditions | None = None,
               driver: DriverSettings | None = None) -> list[Run]:
    """One run per road friction, replaying ``test`` on its own vehicle and on its road's bank and grade."""
    f = test.frame
    man = replay(f["t"].to_numpy(dtype=float), f["swa"].to_numpy(), f["vx"].to_numpy(), name=f"replay of {test.name}")
    return [Run(test.vehicle, man, logged_road(f, mu), stops or StopConditions(), driver or DriverSettings(),
                name=f"{test.name}_mu{mu:g}") for mu in mus]


def simulate_runs(runs: Sequence[Run], threads: int = 1) -> list[SimResult]:
    """``sim.simulator.simulate(runs, threads=threads)``, the simulator imported when this is called: a process
    that hands it to a worker (which has the simulator) never imports numba or MuJoCo itself."""
    from .simulator import simulate

    return simulate(list(runs), threads=threads)


def regenerate(test: LoggedTest, mus: Iterable[float], stops: StopConditions | None = None,
               driver: DriverSettings | None = None, *, executor: Executor | None = None,
               threads: int = 1) -> list[SimResult]:
    """Simulate the regenerations of ``test`` (one per friction value) in one batch; time as in the log.

    ``executor``: simulate them in a worker of this ``concurrent.futures`` executor (the command line's: a
    process forked from a server that imported the simulator while this one read the log; a worker that fails to
    start or dies is warned of, and the runs simulated here); ``threads``: in as many threads (``simulate``). The
    same results either way."""
    runs = regen_runs(test, mus, stops, driver)
    if executor is None:
        results = simulate_runs(runs, threads)
    else:
        from concurrent.futures import BrokenExecutor

        try:
            results = executor.submit(simulate_runs, runs, threads).result()
        except BrokenExecutor as exc:  # the worker could not start or died: simulated here, and said so
            warnings.warn(f"regen of {test.name}: the simulator's worker process failed ({exc!r}); simulated in "
                          "this process instead", RuntimeWarning, stacklevel=2)
            results = simulate_runs(runs, threads)
    t0 = float(test.frame["t"].iloc[0])
    for r in results:
        r.frame["t"] = r.frame["t"] + t0
    return results





def replay_fidelity(test: LoggedTest, vehicle_from_eight_numbers: bool = True) -> dict:
    """How well the simulator reproduces a logged test replayed at its own friction (``test.mu``).

    Returns yaw-rate RMS error relative to the RMS of the logged yaw rate, the correlation of vy, the ratio of
    vy standard deviations (simulated / logged) and the vx RMS error (kph). With ``vehicle_from_eight_numbers``
    the sidecar's ``[simulator]`` table is ignored except the drivetrain.
    """
    from velheal.models.logio import LoggedTest
    from velheal.models.vehicle import Vehicle

    vehicle = test.vehicle
    if vehicle_from_eight_numbers:
        vehicle = Vehicle.from_mapping({**vehicle.sidecar(), "drivetrain": vehicle.drivetrain})
    mu = test.mu if test.mu is not None else 0.9
    replay_test = LoggedTest(test.frame, vehicle, test.test, test.metadata, test.path)
    res = regenerate(replay_test, [mu], StopConditions.none())[0]
    n = min(len(res.frame), len(test.frame))
    sim, log = res.frame.iloc[:n], test.frame.iloc[:n]
    r_log = log["yaw_rate"].to_numpy(float)
    r_sim = sim["yaw_rate"].to_numpy(float)
    vy_log, vy_sim = log["vy"].to_numpy(float), sim["vy"].to_numpy(float)
    return {
        "log": test.name, "vehicle": vehicle.name, "mu": mu, "status": res.status,
        "yaw_rate_rel_rms_err": float(np.sqrt(np.mean((r_sim - r_log) ** 2)) / np.sqrt(np.mean(r_log ** 2))),
        "vy_corr": float(np.corrcoef(vy_sim, vy_log)[0, 1]),
        "vy_std_ratio": float(np.std(vy_sim) / np.std(vy_log)),
        "vx_rms_err_kph": float(np.sqrt(np.mean((sim["vx"].to_numpy(float) - log["vx"].to_numpy(float)) ** 2))
                                * 3.6),
    }

__all__ = ["logged_road", "regen_runs", "regenerate", "replay_fidelity", "simulate_runs"]
