"""Replay every shipped CommonRoad log with only its eight vehicle numbers; write benchmarks/results/fidelity.md."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import pandas as pd

from velheal.models.logio import data_root, read_log
from velheal.sim.regen import replay_fidelity

logs = sorted(p for p in (data_root() / "logs").glob("*.parquet") if not p.name.endswith("_noisy.parquet"))
table = pd.DataFrame([replay_fidelity(read_log(p, require=["vx", "vy"])) for p in logs])
summary = (f"\nmedian yaw-rate relative RMS error {table.yaw_rate_rel_rms_err.median():.3f} (target <= 0.15), "
           f"median vy correlation {table.vy_corr.median():.3f} (target >= 0.95)\n")
print(table.to_string(index=False))
print(summary)
out = os.path.join(os.path.dirname(__file__), "results", "fidelity.md")
with open(out, "w") as fh:
    fh.write("# Replay of the CommonRoad multi-body logs (eight vehicle numbers + drivetrain)\n\n```\n"
             + table.to_string(index=False) + "\n```\n" + summary)
