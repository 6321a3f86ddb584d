"""Regeneration frictions around a calibrated friction (issue 11): which spread heals a test best.

Per log: ``velheal calibrate`` on the log (its measured channels only: vy never enters), ``velheal regen`` of the
log with the calibrated car at each candidate spread of frictions (factors times the calibrated friction),
``velheal heal`` of the base store with it, and NW / GPR ``estimate`` of the log with the healed store against
its truth. The shipped rule (``pipelines.regen.CALIBRATED_MU_FACTORS``) is chosen on the development logs
(``tools.dev_logs``, never shipped or scored) among the logs whose friction the calibration identifies (the
rule applies to those only); the shipped logs are reported, not chosen on.

Run: ``python -m benchmarks.regen_spread --base STORE --dev DEV_DIR [--shipped] [--work DIR]``; the table goes
to ``benchmarks/results/regen_spread.md``. ``--work`` keeps the calibrated cars and healed stores (a rerun
reuses them).
"""

from __future__ import annotations

import argparse
import math
import re
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

SPREADS = {"0.8-1.1": (0.8, 0.9, 1.0, 1.1), "0.9-1.05": (0.9, 0.95, 1.0, 1.05), "0.95-1.05": (0.95, 1.0, 1.05),
           "1.0": (1.0,)}
PREVIOUS, CHOSEN = "0.8-1.1", "0.9-1.05"
SHIPPED = ("lat2_step_steer_70kph_noisy", "lat3_low_speed_step_steer_wet_noisy", "lat4_harsh_steer_ice_lt20kph_noisy",
           "lat5_low_speed_harsh_steer_wet_noisy", "lat6_flick_80kph_noisy")


def velheal(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "velheal", *map(str, args)], capture_output=True, text=True,
                          check=True)


def rmse(log: Path, store: Path, method: str, out: Path) -> float:
    done = velheal("estimate", log, "--reference", store, "--target", "vy", "--method", method, "--out", out)
    return float(re.search(r"RMSE ([0-9.]+)", done.stdout + done.stderr).group(1))


def one_log(log: Path, base: Path, work: Path) -> dict:
    stem = log.name.removesuffix(".parquet")
    d = work / stem
    d.mkdir(parents=True, exist_ok=True)
    car = d / "car.vehicle.toml"
    if not car.exists():
        velheal("calibrate", log, "--vehicle", log.with_name(stem + ".vehicle.toml"), "--out", car)
    mu = tomllib.loads(car.read_text())["calibration"]["parameters"]["mu"]
    row = {"log": stem, "mu": float(mu["value"]), "identifiable": bool(mu.get("identifiable")),
           "base": {m: rmse(log, base, m, d / f"base_{m}.parquet") for m in ("nw", "gpr")}}
    for name, factors in SPREADS.items():
        mus = [round(k * row["mu"], 3) for k in factors]
        regen, healed = d / f"regen_{name}", d / f"healed_{name}"
        if not (healed / "_manifest.json").exists():
            velheal("regen", log, "--vehicle", car, *[a for m in mus for a in ("--mu", m)], "--out", regen, "--quiet")
            velheal("heal", "--reference", base, "--add", regen, "--out", healed)
        row[name] = {m: rmse(log, healed, m, d / f"{name}_{m}.parquet") for m in ("nw", "gpr")}
        print(stem, name, mus, row[name], flush=True)
    return row


def geometric_mean_ratio(rows: list[dict], a: str, b: str) -> float:
    ratios = [r[b][m] / r[a][m] for r in rows if r["identifiable"] for m in ("nw", "gpr")]
    return math.exp(sum(map(math.log, ratios)) / len(ratios)) if ratios else math.nan


def table(rows: list[dict]) -> list[str]:
    head = "| log | calibrated mu (identifiable) | " + " | ".join(f"NW / GPR {s}" for s in ("base", *SPREADS)) + " |"
    lines = [head, "|---|---|" + "---|" * (1 + len(SPREADS))]
    for r in rows:
        cells = [f"{r[s]['nw']:.4f} / {r[s]['gpr']:.4f}" for s in ("base", *SPREADS)]
        lines.append(f"| {r['log']} | {r['mu']:.3g} ({'yes' if r['identifiable'] else 'no'}) | " + " | ".join(cells) + " |")
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="the base reference store")
    ap.add_argument("--dev", type=Path, required=True, help="folder of development logs (tools/dev_logs.py)")
    ap.add_argument("--shipped", action="store_true", help="also report the shipped harsh and step-steer logs")
    ap.add_argument("--work", type=Path, help="keep the calibrated cars and healed stores here")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "regen_spread.md")
    args = ap.parse_args(argv)
    from velheal.models.logio import data_root

    work = args.work or Path(tempfile.mkdtemp(prefix="regen_spread_"))
    started = time.perf_counter()
    dev = [one_log(p, args.base, work) for p in sorted(args.dev.glob("dev_*_noisy.parquet"))]
    shipped = ([one_log(data_root() / "logs" / f"{s}.parquet", args.base, work) for s in SHIPPED]
               if args.shipped else [])
    intro = ("vy RMSE (m/s) of each noisy log estimated with the base store healed by the log's own regeneration "
             "with the car calibrated on it (`velheal calibrate` reads the measured channels only), at each spread "
             "of frictions around the calibrated friction (factors times it). The rule applies where the "
             "calibration identifies the friction; elsewhere regen starts at the friction it proved.")
    others = ", ".join(f"{s} / {PREVIOUS} {geometric_mean_ratio(dev, PREVIOUS, s):.3f}"
                       for s in SPREADS if s not in (PREVIOUS, CHOSEN))
    choice = (f"Where the friction is identifiable, NW and GPR: RMSE ratio {CHOSEN} / {PREVIOUS}, geometric mean "
              f"{geometric_mean_ratio(dev, PREVIOUS, CHOSEN):.3f}; {others}. Shipped: {CHOSEN} "
              "(`pipelines.regen.CALIBRATED_MU_FACTORS`).")
    lines = [f"# benchmarks/regen_spread.py, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", "", intro, "",
             "## Development logs (the choice)", "", *table(dev), "", choice, ""]
    if shipped:
        lines += ["## Shipped logs (reported, not chosen on)", "", *table(shipped), "",
                  (f"Identifiable friction, NW and GPR: {CHOSEN} / {PREVIOUS} geometric mean "
                   f"{geometric_mean_ratio(shipped, PREVIOUS, CHOSEN):.3f}."), ""]
    lines.append(f"{time.perf_counter() - started:.0f} s.")
    from velheal.atomic import write_text

    write_text(args.out, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
