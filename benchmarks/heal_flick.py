"""Issue 4, acceptance 1: held-out simulator flicks near the limit of vehicles not in the sweep (not the
Equinox), NW/GPR vy RMSE with the base store and with the manifold-healed store.

Run after `velheal demo`: `python benchmarks/heal_flick.py [DEMO_DIR]` (default out/demo; it reads its
stores/base and stores/healed_manifold).
Writes benchmarks/results/heal_flick.md.
"""

import os
import sys
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")
warnings.simplefilter("ignore")

from pathlib import Path

import pandas as pd

from velheal.estimator import KernelEstimator, ReferenceStore, evaluate
from velheal.healing.constants import vehicle_constants
from velheal.healing.sweep import limit_swa_deg
from velheal.models.logio import load_vehicle
from velheal.models.sensors import SensorNoise
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, StopConditions, simulate

demo = Path(sys.argv[1] if len(sys.argv) > 1 else "out/demo")
stores = {name: ReferenceStore.load(demo / "stores" / name) for name in ("base", "healed_manifold")}
cases = []
for key in ("c_class", "d_class", "c_class_hatchback", "e_class"):
    v = load_vehicle(key)
    for kph, mu in ((80, 0.6), (60, 0.8)):
        swa = 1.1 * limit_swa_deg(v, kph, mu)
        cases.append(Run(v, M.flick(kph, swa), Road.uniform(mu), StopConditions(), name=f"{key}_flick{kph}_mu{mu}",
                         sensor_noise=SensorNoise(), seed=len(cases)))
results = simulate(cases)
rows = []
for method in ("nw", "gpr"):
    est = {n: KernelEstimator("vy", method).fit(s) for n, s in stores.items()}
    for res in results:
        f = res.frame
        row = {"test": res.run.name, "method": method, "max_abs_vy": float(f.vy.abs().max()),
               "stop": res.stop_reason}
        for n, e in est.items():
            row[n] = evaluate(f["vy"].to_numpy(), e.predict(f, vehicle_constants(res.run.vehicle)))["rmse"]
        row["ratio"] = row["healed_manifold"] / row["base"]
        rows.append(row)
table = pd.DataFrame(rows)
print(table.round(3).to_string(index=False))
summary = table.groupby("method")[["base", "healed_manifold", "ratio"]].mean()
print(summary.round(3))
out = Path(__file__).parent / "results" / "heal_flick.md"
out.write_text("# Held-out simulator flicks (noisy), vy RMSE m/s: base vs manifold-healed store\n\n```\n"
               + table.round(3).to_string(index=False) + "\n\nmeans:\n" + summary.round(3).to_string() + "\n```\n")
