"""Issue 12 acceptance figures of ``--method fused`` on the shipped logs (clean and noisy) and the real Stanford run.

vy: RMSE of kf, nw, gpr and fused (nw and gpr inside) on the base store, and on the healed stores for the harsh
tests (healed_regen for the low-speed tests 3-5, healed_manifold for the flick); 95 % coverage; vx RMSE on every
log; Stanford 200-275 s with the base store (which never saw the run) and a figure. The fused noise settings were
fitted on simulator data (tools/fit_fused_noise.py), never on these logs.

    .venv/bin/python benchmarks/fused_acceptance.py --stores /work/stores --out benchmarks/results/fused_acceptance.md
"""

from __future__ import annotations

import argparse
import math
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from velheal.estimator import ReferenceStore
from velheal.estimator.fused import FusedNoise
from velheal.models.logio import data_root, read_log
from velheal.pipelines.estimate import fitted_estimator, metrics_of, run_estimation
from velheal.pipelines.figures import methods_overlay

LATERAL = ("lat1_dlc_85kph_dry", "lat2_step_steer_70kph", "lat3_low_speed_step_steer_wet",
           "lat4_harsh_steer_ice_lt20kph", "lat5_low_speed_harsh_steer_wet", "lat6_flick_80kph")
LONGITUDINAL = ("lon1_wide_speed_range", "lon2_dlc_mu06", "lon3_accel_brake_steer_mu06")
HARSH = {"lat4_harsh_steer_ice_lt20kph": "healed_regen", "lat5_low_speed_harsh_steer_wet": "healed_regen",
         "lat6_flick_80kph": "healed_manifold", "lat3_low_speed_step_steer_wet": "healed_regen"}
STANFORD = "stanford_20140222_01_01_03_250lm_first_half"


def _rmse(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stores", required=True, help="folder with base/ (and healed_regen/, healed_manifold/)")
    p.add_argument("--out", required=True)
    p.add_argument("--figures", default="benchmarks/results/figures")
    args = p.parse_args()
    warnings.simplefilter("ignore")
    root = Path(args.stores)
    names = ["base"] + [n for n in ("healed_regen", "healed_manifold") if (root / n / "_manifest.json").exists()]
    stores = {n: ReferenceStore.load(root / n) for n in names}
    est = {}
    for s, store in stores.items():
        for m in ("nw", "gpr"):
            est[(m, s)] = fitted_estimator(store, "vy", m)
            est[(f"fused-{m}", s)] = fitted_estimator(store, "vy", "fused", kernel=m)
    lines = ["# `--method fused`: acceptance figures (issue 12)", "",
             f"Noise settings (fitted on simulator data, `tools/fit_fused_noise.py`): `{FusedNoise().describe()}`", "",
             "## vy RMSE (m/s) and 95 % coverage of the fused interval", "",
             "| log | store | kf | nw | gpr | fused-nw | fused-gpr | best single | fused-nw / best | fused-gpr / best "
             "| coverage nw / gpr | fused vx RMSE |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    logs = data_root() / "logs"
    for base in LATERAL + LONGITUDINAL:
        for suffix in ("", "_noisy"):
            test = read_log(logs / f"{base}{suffix}.parquet")
            kf = metrics_of(test, run_estimation(test, "vy", "kf"))["rmse"]
            for s in stores:
                if s != "base" and HARSH.get(base) != s:
                    continue
                r = {}
                cov = {}
                vx = {}
                for m in ("nw", "gpr", "fused-nw", "fused-gpr"):
                    res = run_estimation(test, "vy", "fused" if m.startswith("fused") else m, est[(m, s)])
                    mm = metrics_of(test, res)
                    r[m], cov[m] = mm["rmse"], mm["coverage"]
                    if m.startswith("fused"):
                        vx[m] = _rmse(res.frame["vx_est"], test.frame["vx"])
                best = min(kf, r["nw"], r["gpr"])
                lines.append(f"| {base}{suffix} | {s} | {kf:.4f} | {r['nw']:.4f} | {r['gpr']:.4f} | "
                             f"{r['fused-nw']:.4f} | {r['fused-gpr']:.4f} | {best:.4f} | "
                             f"{r['fused-nw'] / best:.2f} | {r['fused-gpr'] / best:.2f} | "
                             f"{cov['fused-nw']:.2f} / {cov['fused-gpr']:.2f} | {vx['fused-nw']:.4f} |")
                print(lines[-1], flush=True)
    lines += ["", "## vx RMSE (m/s) on the longitudinal logs (target 0.083 m/s = 0.3 kph)", "",
              "| log | wheel-speed kf | nw | fused-nw | fused-gpr |", "|---|---|---|---|---|"]
    for base in LONGITUDINAL:
        for suffix in ("", "_noisy"):
            test = read_log(logs / f"{base}{suffix}.parquet")
            kf = metrics_of(test, run_estimation(test, "vx", "kf"))["rmse"]
            nw = metrics_of(test, run_estimation(test, "vx", "nw", fitted_estimator(stores["base"], "vx", "nw")))
            fn = metrics_of(test, run_estimation(test, "vx", "fused", est[("fused-nw", "base")]))["rmse"]
            fg = metrics_of(test, run_estimation(test, "vx", "fused", est[("fused-gpr", "base")]))["rmse"]
            lines.append(f"| {base}{suffix} | {kf:.4f} | {nw['rmse']:.4f} | {fn:.4f} | {fg:.4f} |")
            print(lines[-1], flush=True)
    test = read_log(data_root() / "real" / f"{STANFORD}.parquet", require=("vx", "vy"))
    f = test.frame
    seg = replace(test, frame=f[(f["t"] >= 200.0) & (f["t"] <= 275.0)].reset_index(drop=True))
    lines += ["", "## Stanford run, 200-275 s, base store (never saw the run); target 0.3 m/s, goal 0.15", "",
              "| method | vy RMSE (m/s) | sideslip RMSE (deg) | coverage |", "|---|---|---|---|"]
    vx_true = seg.frame["vx"].to_numpy(float)
    beta_true = np.degrees(np.arctan2(seg.frame["vy"].to_numpy(float), vx_true))
    curves = []
    for m in ("kf", "nw", "gpr", "fused-nw", "fused-gpr"):
        method = "fused" if m.startswith("fused") else m
        res = run_estimation(seg, "vy", method, est.get((m, "base")))
        mm = metrics_of(seg, res)
        vx_est = res.frame["vx_est"].to_numpy(float) if method == "fused" else vx_true
        beta = np.degrees(np.arctan2(res.frame["estimate"].to_numpy(float), vx_est))
        cover = "" if math.isnan(mm["coverage"]) else f"{mm['coverage']:.2f}"
        lines.append(f"| {m} | {mm['rmse']:.4f} | {_rmse(beta, beta_true):.3f} | {cover} |")
        print(lines[-1], flush=True)
        curves.append((f"{m} / base", res.frame))
    lines.append(f"\nThe segment's own sideslip RMS: {float(np.sqrt(np.mean(beta_true ** 2))):.2f} deg.")
    fig = methods_overlay(seg, curves, "vy", Path(args.figures) / "fused_stanford_200_275.png",
                          title="Stanford 200-275 s, base store")
    lines.append(f"\n![Stanford 200-275 s]({Path(fig).relative_to(Path(args.out).parent)})")
    Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(args.out)


if __name__ == "__main__":
    main()
