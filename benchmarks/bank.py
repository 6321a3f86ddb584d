"""Issue 12 item 5: vy on a 3 deg road bank, fused against the kernels alone (which read the bank's g sin(phi) as
lateral acceleration) and kf.

A steady turn (inside of the curve down 3 deg, as a banked curve is built) and a double lane change on a 3 deg
crossfall (left side up), each also on a level road for contrast; simulated with the project's simulator on a
Table 6.1 vehicle, clean and with the sensor noise of the log generators (``models.sensors.SensorNoise`` defaults,
a constant accelerometer and gyro offset drawn per log among them). Estimated with nw and gpr on the base store,
fused (nw and gpr inside) with the shipped noise settings (fitted once on level simulator data by
``tools/fit_fused_noise.py``, never on these logs), and kf. Nothing here is fitted on these logs.

    .venv/bin/python -m benchmarks.bank [--store STORE] [--out benchmarks/results/bank.md]

(about 8 minutes on 2 cores; the store defaults to the demo's base store, ``out/demo/stores/base``, or the shared
``/work/stores/base``).
"""

from __future__ import annotations

import argparse
import math
import warnings
from pathlib import Path

import numpy as np

from velheal.atomic import write_text
from velheal.estimator import ReferenceStore
from velheal.estimator.fused import FusedNoise
from velheal.models.logio import LoggedTest, load_vehicle
from velheal.models.sensors import SensorNoise
from velheal.pipelines.estimate import fitted_estimator, metrics_of, run_estimation
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, simulate

BANK_RAD = math.radians(3.0)
VEHICLE = "d_class"
NOISE_SEEDS = (12, 112)  # two noisy logs per case: seed + the maneuver's index
TARGET_MPS = 0.1  # issue 12 item 5: fused vy RMSE at most this on the bank
DEFAULT_STORES = ("out/demo/stores/base", "/work/stores/base")
METHODS = ("kf", "nw", "gpr", "fused-nw", "fused-gpr")


def cases() -> list[tuple[str, M.Maneuver, float]]:
    """(name, maneuver, bank_rad): a left steady turn with its inside down and a double lane change on a crossfall
    with the left side up, each on a level road too; at moderate lateral acceleration (steady 3 m/s^2, lane-change
    peaks 4 m/s^2 on the level road: ordinary driving, the regime the bank question is about) and harsh (5 and
    6.4 m/s^2, past the linear tires, reported for what every method does there)."""
    out = []
    for level, turn_swa, dlc_swa in (("moderate", 27.0, 36.0), ("harsh", 45.0, 60.0)):
        turn = M.step_steer(70, turn_swa, duration_s=20.0)
        dlc = M.lane_change(80, dlc_swa, double=True, period_s=2.5)
        out += [(f"{level} steady turn, bank 3 deg (inside down)", turn, -BANK_RAD),
                (f"{level} steady turn, level", turn, 0.0),
                (f"{level} double lane change, bank 3 deg (left up)", dlc, BANK_RAD),
                (f"{level} double lane change, level", dlc, 0.0)]
    return out


def logs() -> list[tuple[str, str, LoggedTest]]:
    """(case, 'clean' | 'noisy, seed N', log) for every case, simulated in one batch."""
    vehicle = load_vehicle(VEHICLE)
    runs = []
    for i, (name, man, bank) in enumerate(cases()):
        road = Road.uniform(0.9).tilted(bank_rad=bank) if bank else Road.uniform(0.9)
        runs.append(Run(vehicle, man, road, name=f"{name}|clean"))
        for seed in NOISE_SEEDS:  # the same noise (and sensor offsets) on the banked and the level road
            runs.append(Run(vehicle, man, road, name=f"{name}|noisy, seed {seed + i // 2}",
                            sensor_noise=SensorNoise(), seed=seed + i // 2))
    out = []
    for res in simulate(runs):
        if res.status != "ok":
            raise RuntimeError(f"{res.run.name}: simulation {res.status} ({res.stop_reason})")
        name, variant = res.run.name.split("|")
        out.append((name, variant, LoggedTest(res.frame, vehicle, {"mu": 0.9})))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = next((s for s in DEFAULT_STORES if (Path(s) / "_manifest.json").exists()), DEFAULT_STORES[0])
    p.add_argument("--store", default=default, help=f"the base reference store (default {default})")
    p.add_argument("--out", default="benchmarks/results/bank.md")
    args = p.parse_args()
    warnings.simplefilter("ignore")
    store = ReferenceStore.load(Path(args.store))
    est = {m: fitted_estimator(store, "vy", m) for m in ("nw", "gpr")}
    est.update({f"fused-{m}": fitted_estimator(store, "vy", "fused", kernel=m) for m in ("nw", "gpr")})
    rows = []
    for name, variant, test in logs():
        r = {}
        for m in METHODS:
            res = run_estimation(test, "vy", "fused" if m.startswith("fused") else m, est.get(m))
            r[m] = metrics_of(test, res)["rmse"]
            if m == "fused-nw":
                fr = res.frame
                kernel_err = float(np.sqrt(np.mean((fr["kernel_vy"] - test.frame["vy"]) ** 2)))
                r["kernel-in-fused"] = kernel_err
        f = test.frame
        beta_deg = float(np.degrees(np.sqrt(np.mean(np.arctan2(f["vy"], f["vx"]) ** 2))))
        rows.append((name, variant, float(np.sqrt(np.mean(f["vy"] ** 2))), beta_deg, r))
        print(name, variant, {k: round(v, 4) for k, v in r.items()}, flush=True)
    lines = ["# vy on a 3 deg road bank (issue 12 item 5)", "",
             f"`python -m benchmarks.bank`: {VEHICLE} (a Table 6.1 vehicle, in the base store), simulated with the "
             "project's simulator (gravity tilted in the heading frame), mu 0.9; noisy = `SensorNoise()` defaults, "
             f"seeds {NOISE_SEEDS} + the maneuver's index (banked and level logs of one maneuver share their noise and "
             f"sensor offsets, so that a pair differs by the bank alone). Store: `{args.store}` (never saw a tilted "
             "road). Fused noise settings: the "
             f"shipped ones, `{FusedNoise().describe()}` (fitted on level simulator data; not tuned here).", "",
             "vy RMSE (m/s) over the whole log (the fused filter starts on the bank: its bias states learn it "
             f"within the log); target: fused <= {TARGET_MPS} m/s on the bank.", "",
             "| case | log | vy RMS (m/s) | sideslip RMS (deg) | kf | nw | gpr | fused-nw | fused-gpr "
             "| kernel inside fused-nw |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, variant, vy_rms, beta, r in rows:
        cells = " | ".join(f"{r[m]:.4f}" for m in METHODS)
        lines.append(f"| {name} | {variant} | {vy_rms:.3f} | {beta:.2f} | {cells} | {r['kernel-in-fused']:.4f} |")
    lines += ["", "Mean vy RMSE (m/s) over the clean and noisy logs of a group, and the fused filter's worst:", "",
              "| group | road | logs | kf | nw | gpr | fused-nw | fused-gpr | worst fused |", "|---|---|---|---|---|---|---|---|---|"]
    for level in ("moderate", "harsh"):
        for road in ("bank", "level"):
            group = [r for name, _v, _a, _b, r in rows if name.startswith(level) and (road in name)]
            means = " | ".join(f"{np.mean([r[m] for r in group]):.4f}" for m in METHODS)
            worst = max(max(r["fused-nw"], r["fused-gpr"]) for r in group)
            lines.append(f"| {level} | {road} | {len(group)} | {means} | {worst:.4f} |")
    for level in ("moderate", "harsh"):
        banked = [r for name, _v, _a, _b, r in rows if "bank" in name and name.startswith(level)]
        worst = max(max(r["fused-nw"], r["fused-gpr"]) for r in banked)
        lines += ["", f"{level}: worst fused vy RMSE on the bank {worst:.4f} m/s "
                  f"({'meets' if worst <= TARGET_MPS else 'misses'} the {TARGET_MPS} m/s target)."]
    write_text(Path(args.out), "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
