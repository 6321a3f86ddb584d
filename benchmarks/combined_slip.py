"""Fidelity with a weaker combined-slip coupling (issue 10 item 4; the ``combined_slip_coupling`` key).

The CommonRoad multi-body tire (the shipped logs' generator) combines slips with the Magic Formula's
weighting ``G_yk = cos(C_yk atan(B_yk kappa))``, which at the slips of braking or driving in a turn leaves a
tire nearly all of its cornering stiffness (0.4 % lost at kappa 0.012), where the brush model's isotropic
combination (coupling 1, the presets) takes it by the share of the friction used (17 % at 44 %). Per log with
braking or driving in a turn: calibrate on its noisy variant (as ``benchmarks/calibration.py``: measured channels
only, never vy) with the coupling held at 1 and at 0, replay at the calibrated friction, compare with the clean
twin (yaw rate and ay relative RMS) and the ground-truth vy (correlation, standard-deviation ratio).

Run: ``python -m benchmarks.combined_slip``; writes ``benchmarks/results/combined_slip.md``.
"""

from __future__ import annotations

import os
import time
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

from benchmarks.calibration import TARGETS, clean_twin, replay_metrics
from velheal.models.logio import data_root, read_log
from velheal.pipelines.calibrate import replay_kinematic_residual
from velheal.sim.calibrate import RESTRICTED_FITS
from velheal.sim.calibrate import calibrate as _calibrate

LOGS = ("lon3_accel_brake_steer_mu06", "lon1_wide_speed_range", "lat6_flick_80kph")
COUPLINGS = (1.0, 0.0)
METRICS = ("yaw_rel", "ay_rel", "vy_corr", "vy_std")
OUT = Path(__file__).parent / "results" / "combined_slip.md"


def main() -> None:
    calibrate = partial(_calibrate, at_bound="keep", restricted=RESTRICTED_FITS, score=replay_kinematic_residual)
    lines = ["# Calibrated fidelity with the combined-slip coupling held at 1 (presets) and at 0", "",
             __doc__.split("\n\n")[1].replace("\n", " "), "",
             f"Targets: yaw rate <= {TARGETS['yaw_rel']}, ay <= {TARGETS['ay_rel']}, vy correlation >= "
             f"{TARGETS['vy_corr']}, vy std ratio {TARGETS['vy_std'][0]}-{TARGETS['vy_std'][1]}.", "",
             "| log | coupling | yaw rel | ay rel | vy corr | vy std | fitted | calibration s |",
             "|---|---|---|---|---|---|---|---|"]
    for name in LOGS:
        noisy = data_root() / "logs" / f"{name}_noisy.parquet"
        test, truth = read_log(noisy, require=["vx", "vy"]), clean_twin(noisy)
        for c in COUPLINGS:
            t0 = time.perf_counter()
            cal = calibrate([test], test.vehicle.replace(combined_slip_coupling=c))
            wall = time.perf_counter() - t0
            m = replay_metrics(test, cal.vehicle, cal.mu, truth)
            lines.append(f"| {name} | {c:g} | " + " | ".join(f"{m[k]:.3f}" for k in METRICS)
                         + f" | {', '.join(cal.fitted) or '-'} | {wall:.0f} |")
            print(lines[-1], flush=True)
    OUT.write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
