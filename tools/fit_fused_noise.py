"""Fit the fused estimator's noise settings (``estimator.fused.FusedNoise``) on simulator data only.

Leave-vehicles-out: a reference store is built from the base maneuver library of four Table 6.1 vehicles and
healed with the harsh-maneuver sweep of one of them (as `velheal demo` heals with the Equinox); the fit runs are
the other two vehicles' library maneuvers (another seed, so other speeds and levels) and a few of their harsh
flicks, with automotive-grade sensor noise, each simulated with its axles' cornering stiffness off the nominal
value the filter's bicycle model uses by a random factor in 0.7-1.3 (the parameter error of a real car). No
shipped or real log is read. Coordinate descent over a few settings on a log grid, objective: mean vy RMSE + mean vx RMSE over the runs; then ``interval_scale``, the
factor on the reported half-widths that puts 95 % of the fit samples' vy inside (estimates unchanged).

    .venv/bin/python tools/fit_fused_noise.py --store-dir /work/stores/fused_fit \
        --out benchmarks/results/fused_noise_fit.md
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from velheal.estimator import ReferenceStore
from velheal.estimator.fused import FusedEstimator, FusedNoise
from velheal.healing.library import LibrarySpec, library_runs
from velheal.healing.reference import build_reference, heal, noise_seed, vehicle_constants
from velheal.healing.sweep import SweepSpec, grid, run_sweep
from velheal.models.logio import load_vehicle
from velheal.models.sensors import SensorNoise, apply_sensor_noise
from velheal.sim.simulator import Road, Run, StopConditions, simulate

STORE_VEHICLES = ("d_class", "chevrolet_equinox", "e_class", "c_class_hatchback")
FIT_VEHICLES = ("c_class", "cadillac_escalade")
STIFFNESS_ERROR = 0.3  # each simulated axle's cornering stiffness is the nominal one x U(0.7, 1.3)
SWEEP_VEHICLE = "chevrolet_equinox"  # a store vehicle: its manifold heals the store as in `velheal demo`
SEARCH = {
    "bicycle_ay_mps2": (0.015, 0.05, 0.15, 0.5),
    "bicycle_ay_growth": (0.1, 0.2, 0.4, 0.8, 1.6),
    "kernel_floor_mps": (0.015, 0.03, 0.06, 0.12, 0.25),
    "kernel_count_mps": (0.0, 0.25, 0.5, 1.0),
}


def fit_runs(seed: int = 11, every: int = 4) -> list[tuple]:
    """(name, noisy frame, vehicle) of the fit runs: library maneuvers and flicks of FIT_VEHICLES."""
    runs = library_runs(LibrarySpec(vehicles=FIT_VEHICLES, seed=seed))[::every]
    for key in FIT_VEHICLES:
        spec = SweepSpec(vehicle=key, drivetrain=None, mus=(0.6, 0.9), flick_speeds_kph=(50.0, 80.0),
                         flick_limit_ratios=(0.8, 1.2), ait_cross_kph=())
        v = load_vehicle(key)
        runs += [Run(v, r.build(), Road.uniform(r.mu), StopConditions(), name=f"{key}_{r.id}") for r in grid(spec)
                 if r.maneuver == "flick"]
    rng = np.random.default_rng(seed)
    nominal = {}
    perturbed = []
    for run in runs:  # the simulated car's tires differ from the filter's model, as a real car's do
        kf, kr = rng.uniform(1.0 - STIFFNESS_ERROR, 1.0 + STIFFNESS_ERROR, size=2)
        v = run.vehicle
        car = replace(v, c_alpha_front_n_per_rad=v.c_alpha_front_n_per_rad * kf,
                      c_alpha_rear_n_per_rad=v.c_alpha_rear_n_per_rad * kr)
        nominal[run.name] = v
        perturbed.append(replace(run, vehicle=car))
    noise = SensorNoise()
    out = []
    for res in simulate(perturbed):
        if res.failed or len(res.frame) < 40:
            continue
        f = apply_sensor_noise(res.frame, noise, noise_seed(res.run.name, seed),
                               wheel_radius_m=res.run.vehicle.wheel_radius_m)
        out.append((res.run.name, f, nominal[res.run.name]))
    return out


def interval_scale(est: FusedEstimator, runs, coverage: float = 0.95) -> float:
    """The common factor on the 95 % half-widths that makes ``coverage`` of all fit samples' vy inside them."""
    ratios = []
    for _name, f, v in runs:
        r = est.predict(f, vehicle_constants(v), axle_stiffness_n_per_rad=v.axle_cornering_stiffness)
        ok = r["valid"].to_numpy(bool)
        half = 0.5 * (r["vy_upper"] - r["vy_lower"]).to_numpy(float)[ok] / est.noise.interval_scale
        err = np.abs(r["vy_est"].to_numpy(float)[ok] - f["vy"].to_numpy(float)[ok])
        ratios.append(err / np.maximum(half, 1e-12))
    return float(np.quantile(np.concatenate(ratios), coverage))


def score(est: FusedEstimator, runs) -> dict:
    vy_err, vx_err, cover = [], [], []
    for _name, f, v in runs:
        r = est.predict(f, vehicle_constants(v), axle_stiffness_n_per_rad=v.axle_cornering_stiffness)
        ok = r["valid"].to_numpy(bool)
        vy, vx = f["vy"].to_numpy(float)[ok], f["vx"].to_numpy(float)[ok]
        vy_err.append(math.sqrt(np.mean((r["vy_est"].to_numpy(float)[ok] - vy) ** 2)))
        vx_err.append(math.sqrt(np.mean((r["vx_est"].to_numpy(float)[ok] - vx) ** 2)))
        lo, hi = r["vy_lower"].to_numpy(float)[ok], r["vy_upper"].to_numpy(float)[ok]
        cover.append(float(np.mean((lo <= vy) & (vy <= hi))))
    return {"vy": float(np.mean(vy_err)), "vx": float(np.mean(vx_err)), "coverage": float(np.mean(cover)),
            "objective": float(np.mean(vy_err) + np.mean(vx_err))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store-dir", required=True, help="where the leave-vehicles-out store is (built if absent)")
    p.add_argument("--out", required=True, help="markdown file with the fitted settings and the search")
    p.add_argument("--passes", type=int, default=1)
    args = p.parse_args()
    warnings.simplefilter("ignore")
    store_dir = Path(args.store_dir)
    base, healed = store_dir / "base", store_dir / "healed_manifold"
    if not (base / "_manifest.json").exists():
        build_reference(base, LibrarySpec(vehicles=STORE_VEHICLES), progress=False)
    if not (healed / "_manifest.json").exists():  # the store-side vehicle's harsh manifold, as `velheal demo` heals
        run_sweep(SweepSpec(vehicle=SWEEP_VEHICLE), store_dir / "sweep", workers=1, progress=False)
        heal(base, [store_dir / "sweep"], healed)
    store = ReferenceStore.load(healed)
    t0 = time.perf_counter()
    runs = fit_runs()
    print(f"{len(runs)} fit runs simulated in {time.perf_counter() - t0:.0f} s", flush=True)
    est = FusedEstimator("nw").fit(store)
    noise = FusedNoise()
    log = []

    def evaluate(n: FusedNoise) -> dict:
        est.noise = n
        return score(est, runs)

    best = evaluate(noise)
    log.append(("start", "", best))
    print("start", best, flush=True)
    for _ in range(args.passes):
        for name, values in SEARCH.items():
            for value in values:
                if value == getattr(noise, name):
                    continue
                cand = replace(noise, **{name: value})
                s = evaluate(cand)
                log.append((name, value, s))
                if s["objective"] < best["objective"]:
                    noise, best = cand, s
                    print(f"  {name}={value}: {s}", flush=True)
    est.noise = noise
    k = round(interval_scale(est, runs), 2)
    noise = replace(noise, interval_scale=k)
    best = evaluate(noise)
    print("final", noise.describe(), best, flush=True)
    lines = ["# Fused estimator noise settings, fitted on simulator data (tools/fit_fused_noise.py)", "",
             f"Store: base library of {', '.join(STORE_VEHICLES)}, healed with the {SWEEP_VEHICLE} sweep; fit runs: "
             f"{len(runs)} noisy simulator runs of "
             f"{', '.join(FIT_VEHICLES)} (library maneuvers, seed 11, every 4th; flicks at 50/80 kph, mu 0.6/0.9), "
             f"axle stiffness x U({1 - STIFFNESS_ERROR:g}, {1 + STIFFNESS_ERROR:g}) against the filter's model.",
             "No shipped or real log is read.", "", "Fitted settings:", "", "```",
             *[f"{k} = {v!r}" for k, v in asdict(noise).items()], "```", "",
             f"Fit-set figures: vy RMSE {best['vy']:.4f} m/s, vx RMSE {best['vx']:.4f} m/s, vy 95 % coverage "
             f"{best['coverage']:.3f} (with interval_scale).", "",
             "Search (coordinate descent):", "", "| setting | value | vy RMSE | vx RMSE | coverage |",
             "|---|---|---|---|---|",
             *[f"| {n} | {v} | {s['vy']:.4f} | {s['vx']:.4f} | {s['coverage']:.3f} |" for n, v, s in log]]
    Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(args.out)


if __name__ == "__main__":
    main()
