"""Regeneration of a logged test (thesis section 6.3.1): its swa applied directly, its vx tracked by the PID."""

from __future__ import annotations

from typing import Iterable

from models.logio import LoggedTest

from .maneuvers import replay
from .simulator import DriverSettings, Road, Run, SimResult, StopConditions, simulate


def regen_runs(test: LoggedTest, mus: Iterable[float], stops: StopConditions | None = None,
               driver: DriverSettings | None = None) -> list[Run]:
    """One run per road friction, replaying ``test`` on its own vehicle."""
    f = test.frame
    man = replay(f["t"].to_numpy(), f["swa"].to_numpy(), f["vx"].to_numpy(), name=f"replay of {test.name}")
    return [Run(test.vehicle, man, Road.uniform(float(mu)), stops or StopConditions(),
                driver or DriverSettings(), name=f"{test.name}_mu{mu:g}") for mu in mus]


def regenerate(test: LoggedTest, mus: Iterable[float], stops: StopConditions | None = None,
               driver: DriverSettings | None = None) -> list[SimResult]:
    """Simulate the regenerations of ``test`` (one per friction value) in one batch; time as in the log."""
    runs = regen_runs(test, mus, stops, driver)
    results = simulate(runs)
    t0 = float(test.frame["t"].iloc[0])
    for r in results:
        r.frame["t"] = r.frame["t"] + t0
    return results


__all__ = ["regen_runs", "regenerate"]
