"""``velheal demo``: the main job end to end on shipped data.

Until the estimator and healing stages are wired in, the demo exercises the simulator: it simulates a double
lane change of the Chevrolet Equinox preset as a logged test, regenerates that log at the four default road
frictions with ``velheal regen``'s code path, and draws the overlay figure (like the thesis's Figure 6.10).
"""

from __future__ import annotations

import time
from pathlib import Path

from models.logio import load_vehicle, read_log, write_log
from pipelines.figures import regen_overlay
from pipelines.regen import regenerate
from sim import maneuvers as M
from sim.simulator import Road, Run, simulate


def run_demo(out: Path, quick: bool = False) -> None:
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    vehicle = load_vehicle("chevrolet_equinox")
    print("[1/3] simulating a double lane change at 80 kph, mu 0.9 (Chevrolet Equinox)", flush=True)
    res = simulate(Run(vehicle, M.lane_change(80, 60.0, double=True), Road.uniform(0.9), name="dlc80"))
    log = write_log(out / "logs" / "dlc80.parquet", res.frame, vehicle,
                    test={"maneuver": "double lane change", "mu": 0.9, "source": "velheal simulator"})
    print("[2/3] regenerating it at mu 0.3, 0.5, 0.7, 0.9", flush=True)
    mus = [0.9] if quick else [0.3, 0.5, 0.7, 0.9]
    paths = regenerate(log, mus, out / "regen", progress=True)
    print("[3/3] figure", flush=True)
    original = read_log(log).frame
    regen = {f"mu {mu:g}": read_log(p).frame for mu, p in zip(mus, paths)}
    fig = regen_overlay(original, regen, out / "figures" / "regen_overlay.png",
                        "Double lane change at 80 kph: original (mu 0.9) and regenerated")
    print(f"wrote {fig}  ({time.perf_counter() - t0:.1f} s)", flush=True)
