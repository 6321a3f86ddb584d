"""Kinematic feedback of the kernel estimators' previous vy (``estimate --kinematic-feedback BETA``).

The weight is judged on the development logs (``tools.dev_logs``, never shipped or scored): NW and GPR vy RMSE of
each noisy and clean log with the demo's base store and, where ``benchmarks/regen_spread.py`` left one, the base
store healed by the log's own regeneration with the car calibrated on it (``<work>/<log>/healed_0.9-1.05``), at
each weight, as ratios to the weight 0 (the estimator as before). The shipped logs are reported at the chosen
weight only. Writes ``benchmarks/results/kinematic_feedback.md``.

    python -m benchmarks.kinematic_feedback --dev DEV_LOGS --base STORE --work REGEN_SPREAD_WORK
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from velheal.estimator import KernelEstimator, ReferenceStore
from velheal.healing.constants import vehicle_constants
from velheal.models.logio import data_root, read_log

BETAS = (0.0, 0.25, 0.4, 0.5, 0.6, 0.7)
CHOSEN = 0.5
METHODS = ("nw", "gpr")
SHIPPED = ("lat1_dlc_85kph_dry_noisy", "lat2_step_steer_70kph_noisy", "lat3_low_speed_step_steer_wet_noisy",
           "lat4_harsh_steer_ice_lt20kph_noisy", "lat5_low_speed_harsh_steer_wet_noisy", "lat6_flick_80kph_noisy",
           "lon1_wide_speed_range_noisy", "lon2_dlc_mu06_noisy", "lon3_accel_brake_steer_mu06_noisy")


def rmse_table(log: Path, store: ReferenceStore, betas, trust_log: bool = False) -> dict[tuple[str, float], float]:
    test = read_log(log, trust_log=trust_log)
    vc, truth = vehicle_constants(test.vehicle), test.frame["vy"].to_numpy()
    out = {}
    for method in METHODS:
        for beta in betas:
            est = KernelEstimator("vy", method, kinematic_feedback=beta).fit(store)
            e = est.predict(test.frame, vc)["estimate"].to_numpy() - truth
            out[method, beta] = float(np.sqrt(np.mean(e * e)))
    return out


def cases(logs: list[Path], base: Path, work: Path):
    for log in logs:
        yield log, "base", ReferenceStore.load(base)
        healed = work / log.stem / "healed_0.9-1.05"
        if healed.is_dir():
            yield log, "healed (own regen)", ReferenceStore.load(healed)


def gmean(values) -> float:
    return math.exp(sum(map(math.log, values)) / len(values))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dev", type=Path, required=True, help="folder of development logs (tools/dev_logs.py)")
    ap.add_argument("--base", type=Path, required=True, help="the demo's base store")
    ap.add_argument("--work", type=Path, required=True, help="benchmarks/regen_spread.py's work folder")
    ap.add_argument("--stanford", type=Path, help="folder of the README's Stanford loop (its 200-275 s log "
                    "*_after200s.parquet and the stores healed_regen, healed_both made from the first 200 s)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "kinematic_feedback.md")
    args = ap.parse_args(argv)
    started = time.perf_counter()
    lines = [f"# benchmarks/kinematic_feedback.py, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "",
             "vy RMSE (m/s) with the previous vy fed back as BETA (fed + dt (ay - r u)) + (1 - BETA) estimate "
             "(`estimate --kinematic-feedback BETA`; 0 is the estimator as before), NW / GPR.", "",
             "## Development logs (the choice)", "",
             "| log | store | " + " | ".join(f"beta {b:g}" for b in BETAS) + " |",
             "|---|---|" + "---|" * len(BETAS)]
    ratios: dict[tuple[str, float], list[float]] = {}
    for log, label, store in cases(sorted(args.dev.glob("dev_*.parquet")), args.base, args.work):
        t = rmse_table(log, store, BETAS)
        lines.append(f"| {log.stem} | {label} | " + " | ".join(f"{t['nw', b]:.4f} / {t['gpr', b]:.4f}" for b in BETAS)
                     + " |")
        for m in METHODS:
            for b in BETAS:
                ratios.setdefault((m, b), []).append(t[m, b] / t[m, 0.0])
    lines += ["", "Ratio to beta 0, geometric mean (worst, best) over the cases above:", ""]
    lines += ["| beta | NW | GPR | both |", "|---|---|---|---|"]
    for b in BETAS:
        both = ratios["nw", b] + ratios["gpr", b]
        lines.append(f"| {b:g} | " + " | ".join(f"{gmean(r):.3f} ({max(r):.2f}, {min(r):.2f})"
                                              for r in (ratios["nw", b], ratios["gpr", b], both)) + " |")
    lines += ["", f"Reported weight: {CHOSEN:g} (the largest whose worst case over both kernels stays below 1.5x; "
              "0.6 has the lower geometric mean and a worst case of 1.66x). The option is off by default.", "",
              "## Shipped logs (reported, not chosen on)", "",
              f"| log | store | NW beta 0 | NW beta {CHOSEN:g} | GPR beta 0 | GPR beta {CHOSEN:g} |",
              "|---|---|---|---|---|---|"]
    shipped = [data_root() / "logs" / f"{name}.parquet" for name in SHIPPED]
    for log, label, store in cases(shipped, args.base, args.work):
        t = rmse_table(log, store, (0.0, CHOSEN))
        lines.append(f"| {log.stem} | {label} | {t['nw', 0.0]:.4f} | {t['nw', CHOSEN]:.4f} | {t['gpr', 0.0]:.4f} | "
                     f"{t['gpr', CHOSEN]:.4f} |")
    if args.stanford:
        lines += ["", "## Real Stanford run, 200-275 s (stores that never saw those seconds; reported)", "",
                  f"| store | NW beta 0 | NW beta {CHOSEN:g} | GPR beta 0 | GPR beta {CHOSEN:g} |", "|---|---|---|---|---|"]
        (log,) = args.stanford.glob("*_after200s.parquet")
        for label, path in (("base", args.base), ("healed_regen", args.stanford / "healed_regen"),
                            ("healed_both", args.stanford / "healed_both")):
            t = rmse_table(log, ReferenceStore.load(path), (0.0, CHOSEN), trust_log=True)
            lines.append(f"| {label} | " + " | ".join(f"{t[m, b]:.4f}" for m in METHODS for b in (0.0, CHOSEN)) + " |")
    lines += ["", f"{time.perf_counter() - started:.0f} s."]
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
