"""Fit the fused estimator's noise settings (``estimator.fused.FusedNoise``) on simulator data only.

Stores: the base maneuver library of four Table 6.1 vehicles, and it healed with the harsh-maneuver sweep of one
of them (as `velheal demo` heals with the Equinox). Fit items, never a shipped, development, held-out or real log:
13 noisy CommonRoad multi-body logs made here for the fit (:func:`commonroad_fit_maneuvers`: the independent model
gives the fit the car-to-model mismatch of the bicycle model and of the store that our own simulator cannot) on
both stores, and the other two vehicles' library maneuvers and harsh flicks from our simulator (another seed;
automotive-grade sensor noise; each axle's cornering stiffness off the filter's nominal value by U(0.7, 1.3)) on
the healed store.

Steps: (1) the NW kernel's confidence model, RMS error = c d^p against the mean distance d of its nearest store
rows (log-log least squares over equal-count bins of all fit samples, the kernel on its own recursion); (2)
coordinate descent over the settings in SEARCH, objective the mean over items of fused vy RMSE / the best of
``kf`` and NW on that item (+ a small vx term); (3) the GPR weight on the CommonRoad items; (4) the vy interval
settings (estimates unchanged): a variance model of the fused vy error calibrated per fit item and a conformal
quantile (``estimator.fused.calibrate_vy_interval``), on NW and GPR inside, judged leave-one-log-out.

    .venv/bin/python -m tools.fit_fused_noise --store-dir /work/stores/fused_fit \
        --out benchmarks/results/fused_noise_fit.md
    .venv/bin/python -m tools.fit_fused_noise --store-dir /work/stores/fused_fit \
        --out benchmarks/results/fused_noise_fit.md --interval-only      # step 4 alone, shipped defaults
    .venv/bin/python -m tools.fit_fused_noise --store-dir /work/stores/fused_fit --out /tmp/search.md \
        --search-only bicycle_ay_growth=0.1,0.2,0.4 [--start NAME=V ...]  # step 2 over a few settings only
"""

from __future__ import annotations

import argparse
import math
import re
import time
import warnings
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from velheal.estimator import ReferenceStore
from velheal.estimator.core import SAMPLE_COLUMNS
from velheal.estimator.fused import FusedEstimator, FusedNoise, calibrate_vy_interval, vy_interval_extra
from velheal.estimator.gpr import Z95
from velheal.estimator.selection import MODE_NEIGHBOURS
from velheal.healing.library import LibrarySpec, library_runs
from velheal.healing.reference import build_reference, heal, noise_seed, vehicle_constants
from velheal.healing.sweep import SweepSpec, grid, run_sweep
from velheal.models.logio import load_vehicle, read_log
from velheal.models.observers import BicycleKalmanFilter
from velheal.models.sensors import SensorNoise, apply_sensor_noise
from velheal.sim.simulator import Road, Run, StopConditions, simulate

STORE_VEHICLES = ("d_class", "chevrolet_equinox", "e_class", "c_class_hatchback")
FIT_VEHICLES = ("c_class", "cadillac_escalade")
STIFFNESS_ERROR = 0.3  # each simulated axle's cornering stiffness is the nominal one x U(0.7, 1.3)
SWEEP_VEHICLE = "chevrolet_equinox"  # a store vehicle: its manifold heals the store as in `velheal demo`
SEARCH = {
    "kernel_distance_power": (1.0, 1.5, 2.0, 2.5),
    "q_stiffness_rts": (0.001, 0.003, 0.01),
    "stiffness_ay_max_mps2": (3.0, 4.0, 6.0),
    "kernel_spread_gain": (0.0, 1.0, 3.0),
    "bicycle_ay_growth": (0.05, 0.1, 0.2, 0.4),
    "kernel_floor_mps": (0.015, 0.03, 0.06),
    "kernel_extrapolation_factor": (1.0, 2.0, 4.0),
}
DISTANCE_FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)  # x the fitted kernel error model, as a filter weight
COVERAGE_BAND = (0.90, 0.97)
VX_TARGET_MPS = 0.083
RATIO_FLOOR_MPS = 0.01  # a best single method below this counts as this (a ratio to 0.002 m/s says nothing)
VX_WEIGHT = 0.1
GPR_GAINS = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0)


def commonroad_fit_maneuvers():
    """CommonRoad multi-body maneuvers for the fit only: other cars, speeds, frictions and amplitudes than the
    shipped logs (``tools.commonroad_logs.maneuvers``), the development logs (``tools.dev_logs``) and the held-out
    calibration logs (``benchmarks/calibration.py``), so every figure on those stays held out. The independent
    multi-body model gives the fit the simulator-to-car mismatch of the filter's bicycle model and of the kernel's
    store that our own simulator cannot (its runs agree with the store they came from)."""
    from tools.commonroad_logs import Maneuver as M
    from tools.commonroad_logs import _const, _dlc, bump, smooth_step, tapered_sine

    def step(amp, t0, t1):
        return lambda t: amp * (smooth_step(t, t0, 0.4) - smooth_step(t, t1, 0.5))

    return [
        M("fit_step_60kph_escort_mu09", 1, 0.9, 12.0, "step steer", "fit", "Escort, 45 deg step at 60 kph",
          swa_deg=step(45.0, 2.0, 8.5), speed_kph=_const(60.0)),
        M("fit_step_90kph_vanagon", 3, 1.0, 12.0, "step steer", "fit", "Vanagon, 25 deg step at 90 kph",
          swa_deg=step(25.0, 2.0, 9.0), speed_kph=_const(90.0)),
        M("fit_step_40kph_bmw_mu07", 2, 0.7, 12.0, "step steer", "fit", "BMW, 90 deg step at 40 kph",
          swa_deg=step(90.0, 2.0, 8.0), speed_kph=_const(40.0)),
        M("fit_dlc_70kph_bmw_mu08", 2, 0.8, 12.0, "double lane change", "fit", "BMW, DLC at 70 kph",
          swa_deg=_dlc(35.0, 2.0, 1.2, 1.0), speed_kph=_const(70.0)),
        M("fit_dlc_50kph_vanagon_mu05", 3, 0.5, 13.0, "double lane change", "fit", "Vanagon, DLC at 50 kph",
          swa_deg=_dlc(55.0, 2.0, 1.4, 1.2), speed_kph=_const(50.0)),
        M("fit_sine_50kph_escort", 1, 1.0, 12.0, "sine steer", "fit", "Escort, 60 deg 0.8 Hz sine at 50 kph",
          swa_deg=lambda t: 60.0 * tapered_sine(t, 2.0, 8.0, 0.8), speed_kph=_const(50.0)),
        M("fit_sine_95kph_bmw_mu07", 2, 0.7, 12.0, "sine steer", "fit", "BMW, 20 deg 0.4 Hz sine at 95 kph",
          swa_deg=lambda t: 20.0 * tapered_sine(t, 2.0, 8.0, 0.4), speed_kph=_const(95.0)),
        M("fit_lowspeed_harsh_bmw_mu05", 2, 0.5, 14.0, "low-speed harsh steering", "fit",
          "BMW at 15-22 kph on mu 0.5: 200-320 deg pulses",
          swa_deg=lambda t: (280.0 * bump(t, 1.5, 1.3) - 320.0 * bump(t, 3.3, 1.4) + 200.0 * bump(t, 6.0, 1.1)
                             - 260.0 * (smooth_step(t, 8.5, 0.6) - smooth_step(t, 12.0, 0.6))),
          speed_kph=lambda t: 22.0 - 7.0 * smooth_step(t, 4.0, 4.0)),
        M("fit_lowspeed_harsh_vanagon_mu08", 3, 0.8, 14.0, "low-speed harsh steering", "fit",
          "Vanagon at 20-28 kph on mu 0.8: 150-250 deg pulses",
          swa_deg=lambda t: (200.0 * bump(t, 1.5, 1.2) - 250.0 * bump(t, 3.0, 1.3) + 150.0 * bump(t, 5.5, 1.0)
                             + 180.0 * tapered_sine(t, 8.0, 5.0, 0.6, 0.4)),
          speed_kph=lambda t: 20.0 + 8.0 * smooth_step(t, 3.0, 4.0)),
        M("fit_lowspeed_step_escort_mu03", 1, 0.3, 12.0, "low-speed intense step steer", "fit",
          "Escort at 22 kph on mu 0.3: 240 deg step", swa_deg=step(240.0, 2.0, 8.0), speed_kph=_const(22.0)),
        M("fit_flick_60kph_escort_mu08", 1, 0.8, 12.0, "flick", "fit", "Escort flick at 60 kph on mu 0.8",
          swa_deg=lambda t: 70.0 * bump(t, 6.0, 0.8) - 160.0 * bump(t, 6.72, 0.9), speed_kph=_const(60.0),
          stop_abs_beta_deg=20.0),
        M("fit_flick_90kph_bmw_mu09", 2, 0.9, 12.0, "flick", "fit", "BMW flick at 90 kph on mu 0.9",
          swa_deg=lambda t: 50.0 * bump(t, 6.0, 0.7) - 120.0 * bump(t, 6.62, 0.8), speed_kph=_const(90.0),
          stop_abs_beta_deg=20.0),
        M("fit_accel_brake_escort_mu05", 1, 0.5, 20.0, "acceleration and braking with steering", "fit",
          "Escort on mu 0.5: 20 -> 70 -> 30 kph with a 30 deg 0.4 Hz weave",
          swa_deg=lambda t: 30.0 * tapered_sine(t, 3.0, 14.0, 0.4),
          speed_kph=lambda t: 20.0 + 50.0 * smooth_step(t, 1.0, 7.0) - 40.0 * smooth_step(t, 10.0, 4.0)),
    ]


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


def commonroad_fit_logs(out_dir: Path) -> list[tuple]:
    """(name, noisy frame, sidecar vehicle) of :func:`commonroad_fit_maneuvers`, generated into ``out_dir`` once."""
    from tools.commonroad_logs import write_maneuver

    out = []
    for m in commonroad_fit_maneuvers():
        path = out_dir / f"{m.name}_noisy.parquet"
        if not path.exists():
            write_maneuver(m, out_dir, SensorNoise())
        test = read_log(path, require=("vx", "vy"))
        out.append((m.name, test.frame, test.vehicle))
    return out


def trace(est: FusedEstimator, frame, vehicle) -> dict:
    """One fused pass over ``frame`` with per-sample arrays: estimates, the vy standard deviation of the filter's
    covariance, the kernel-filter disagreement, the kernel's vy and its neighbours' mean distance."""
    st = est.stream(vehicle_constants(vehicle), axle_stiffness_n_per_rad=vehicle.axle_cornering_stiffness)
    sel = est.kernel_.selector_
    cols = ["t", *SAMPLE_COLUMNS]
    rows = []
    every = est.noise.kernel_confidence_every
    d = np.nan
    for i, values in enumerate(zip(*[frame[c].to_numpy(dtype=float).tolist() for c in cols])):
        r = st.step(dict(zip(cols, values)))
        x = st.kernel.last_features
        if x is not None and i % every == 0:
            d = sel.query(sel.scaled(x), MODE_NEIGHBOURS, est.noise.kernel_neighbours, est.noise.kernel_neighbours,
                          guess=math.inf)[0]
        rows.append((r.valid, r.vx, r.vy, r.kernel_vy, math.sqrt(max(st.filter.P[1, 1], 0.0)),
                     math.sqrt(max(st.disagreement2, 0.0)), float(np.mean(d))))
    a = np.array(rows, dtype=float)
    return {"valid": a[:, 0] > 0.5, "vx": a[:, 1], "vy": a[:, 2], "kernel": a[:, 3], "sigma": a[:, 4],
            "disagreement": a[:, 5], "distance": a[:, 6], "vy_true": frame["vy"].to_numpy(float),
            "vx_true": frame["vx"].to_numpy(float)}


def _rmse(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def best_single(items, kernels: dict) -> list[float]:
    """Per fit item the best vy RMSE of the single methods the issue compares against: ``kf`` and NW."""
    out = []
    for _name, f, v, store in items:
        kf = np.asarray(BicycleKalmanFilter(v).run(f), dtype=float)
        nw = kernels[store].predict(f, vehicle_constants(v))["estimate"].to_numpy(float)
        out.append(min(_rmse(kf, f["vy"]), _rmse(nw, f["vy"])))
    return out


def score(ests: dict, items, best: list[float]) -> dict:
    vy, vx, ratio = [], [], []
    for (_name, f, v, store), b in zip(items, best):
        tr = trace(ests[store], f, v)
        ok = tr["valid"]
        vy.append(_rmse(tr["vy"][ok], tr["vy_true"][ok]))
        vx.append(_rmse(tr["vx"][ok], tr["vx_true"][ok]))
        ratio.append(vy[-1] / max(b, RATIO_FLOOR_MPS))
    return {"vy": float(np.mean(vy)), "vx": float(np.mean(vx)), "ratio": float(np.mean(ratio)),
            "worst_ratio": float(np.max(ratio)),
            "objective": float(np.mean(ratio) + VX_WEIGHT * np.mean(vx) / VX_TARGET_MPS)}


def kernel_error_model(traces: list[dict], bins: int = 16) -> tuple[float, float]:
    """(c, p) of RMS kernel error = c x distance^p: least squares on log RMS error against log mean distance in
    equal-count distance bins of all fit samples (the kernel run on its own recursion)."""
    d = np.concatenate([t["distance"][t["valid"]] for t in traces])
    e = np.concatenate([(t["kernel"] - t["vy_true"])[t["valid"]] for t in traces])
    ok = np.isfinite(d) & np.isfinite(e) & (d > 0)
    d, e = d[ok], e[ok]
    edges = np.quantile(d, np.linspace(0.0, 1.0, bins + 1))
    which = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, bins - 1)
    x, y, w = [], [], []
    for b in range(bins):
        m = which == b
        if m.sum() >= 20:
            x.append(math.log(float(np.median(d[m]))))
            y.append(math.log(max(float(np.sqrt(np.mean(e[m] ** 2))), 1e-4)))
            w.append(float(m.sum()))
    p, logc = np.polyfit(x, y, 1, w=np.sqrt(w))
    return float(math.exp(logc)), float(p)


def _interval_log(t: dict) -> tuple:
    """(error, var_vy, disagreement2, vy) over a trace's valid samples, for :func:`calibrate_vy_interval`."""
    ok = t["valid"] & np.isfinite(t["vy_true"])
    return t["vy"][ok] - t["vy_true"][ok], t["sigma"][ok] ** 2, t["disagreement"][ok] ** 2, t["vy"][ok]


def vy_coverage(t: dict, noise: FusedNoise) -> float:
    """Share of a trace's valid samples whose true vy lies inside the vy interval ``noise`` gives (the stream's
    formula, from the trace's covariance and disagreement: the estimates do not depend on the interval)."""
    e, var, d2, vy = _interval_log(t)
    half = noise.interval_z * np.sqrt(noise.interval_covariance ** 2 * var + vy_interval_extra(noise, d2, vy))
    return float(np.mean(np.abs(e) <= half))


def fit_interval(traces: list[dict], names: list[str], noise: FusedNoise, covariance: float = 1.0
                 ) -> tuple[dict, dict]:
    """The vy interval settings fitted on all ``traces`` (:func:`calibrate_vy_interval`, 3 significant digits),
    and per trace its coverage with :data:`PREVIOUS_INTERVAL` (``before``), with the settings fitted on all
    (``in_sample``) and with those fitted leaving out every trace of its log, whatever its store or kernel
    (``held_out``: the figure to judge them by). ``names``: the log of each trace."""
    logs = [_interval_log(t) for t in traces]
    fitted = {k: 0.0 if abs(v) < 1e-6 else float(f"{v:.3g}")  # a weight at the optimiser's zero edge: 0
              for k, v in calibrate_vy_interval(logs, covariance=covariance).items()}
    cov = {"before": [vy_coverage(t, replace(noise, **PREVIOUS_INTERVAL)) for t in traces],
           "in_sample": [vy_coverage(t, replace(noise, **fitted)) for t in traces],
           "held_out": [math.nan] * len(traces)}
    for name in dict.fromkeys(names):
        rest = [lg for lg, n in zip(logs, names) if n != name]
        other = replace(noise, **calibrate_vy_interval(rest, covariance=covariance))
        for i, n in enumerate(names):
            if n == name:
                cov["held_out"][i] = vy_coverage(traces[i], other)
    return fitted, cov


INTERVAL_HEADING = "## vy interval (step 4)"
PREVIOUS_INTERVAL = {"interval_covariance": 1.0, "interval_disagreement": 1.0, "interval_floor_mps": 0.0,
                     "interval_relative": 0.0, "interval_z": Z95}  # before issue 12's coverage fit, for comparison


def interval_section(fitted: dict, cov: dict, labels: list[tuple[str, str, str]]) -> list[str]:
    """Markdown lines of the interval fit: the settings, then per fit item (log, store, kernel) its coverage."""
    def summary(c):
        c = np.asarray(c)
        return (f"median {np.median(c):.3f}, range {c.min():.3f}-{c.max():.3f}, in {COVERAGE_BAND[0]:.2f}-"
                f"{COVERAGE_BAND[1]:.2f}: {int(np.sum((c >= COVERAGE_BAND[0]) & (c <= COVERAGE_BAND[1])))} of "
                f"{len(c)}, below: {int(np.sum(c < COVERAGE_BAND[0]))}, above: {int(np.sum(c > COVERAGE_BAND[1]))}")

    lines = [INTERVAL_HEADING, "",
             "With every other setting as above (the estimates do not depend on these), the fused vy error's variance "
             "model s^2 = (interval_covariance sigma_vy)^2 + (interval_disagreement d)^2 + interval_floor_mps^2 + "
             "(interval_relative vy)^2 (`estimator.fused.calibrate_vy_interval`: interval_covariance the one of "
             f"{', '.join(map(str, COVARIANCE_WEIGHTS))} that puts the most items in the band leave-one-log-out, the "
             "rest such that on every fit item the mean of error^2 / s^2 is near 1), and interval_z, the median over "
             "the items of each item's 95 % quantile of |error| / s. Fitted on the fit items of NW inside and of GPR "
             "inside (GPR on the CommonRoad items only); judged leave-one-log-out (every item of the left-out log, "
             "both stores and kernels, out of the fit).", "",
             "```", *[f"{k} = {v!r}" for k, v in fitted.items()], "```", "",
             f"vy 95 % coverage per fit item, leave-one-log-out: {summary(cov['held_out'])}; with the settings "
             f"fitted on all: {summary(cov['in_sample'])}; with the previous settings (interval_scale 1, "
             f"interval_disagreement 1, z 1.96): {summary(cov['before'])}.", "",
             "| item | store | kernel | previous | in-sample | leave-one-log-out |", "|---|---|---|---|---|---|",
             *[f"| {n} | {s} | {k} | {b:.3f} | {a:.3f} | {h:.3f} |" for (n, s, k), b, a, h
               in zip(labels, cov["before"], cov["in_sample"], cov["held_out"])]]
    return lines


def coordinate_descent(noise: FusedNoise, best: dict, search: dict, evaluate, log: list) -> tuple[FusedNoise, dict]:
    """One pass over ``search`` (setting -> values): each value tried from the best so far, kept when the objective
    falls; every try appended to ``log`` as (setting, value, score). Returns the best settings and score."""
    for name, values in search.items():
        for value in values:
            if value == getattr(noise, name):
                continue
            cand = replace(noise, **{name: value})
            sc = evaluate(cand)
            log.append((name, value, sc))
            print(f"  {name}={value}: {sc}", flush=True)
            if sc["objective"] < best["objective"]:
                noise, best = cand, sc
    return noise, best


def interval_traces(stores: dict, items, cr_names: set, noise: FusedNoise) -> tuple[list, list]:
    """Traces for the interval fit, NW inside on every item and GPR inside on the CommonRoad ones, with labels."""
    traces, labels = [], []
    for kernel in ("nw", "gpr"):
        ests = {s: FusedEstimator(kernel, noise=noise).fit(st) for s, st in stores.items()}
        for n, f, v, s in items:
            if kernel == "nw" or n in cr_names:
                traces.append(trace(ests[s], f, v))
                labels.append((n, s, kernel))
    return traces, labels


COVARIANCE_WEIGHTS = (0.05, 0.1, 0.25, 0.5, 1.0)  # weights on the filter's vy covariance tried (coasting adds apart)
INTERVAL_FORMS = {"rear": "", "both": "both_"}  # the bicycle forms "auto" gives (every fit vehicle understeers:
# "rear"; a car that does not: "both"), and the prefix of their interval settings in FusedNoise


def fit_intervals(stores: dict, items, cr_names: set, noise: FusedNoise) -> tuple[dict, list[str]]:
    """Step 4 once per bicycle form: the fit items traced with that form, its interval model fitted
    (:func:`fit_interval`); returns the FusedNoise settings of both models and the markdown section."""
    updates, section = {}, []
    for form, prefix in INTERVAL_FORMS.items():
        n_form = replace(noise, bicycle_form=form)
        traces, labels = interval_traces(stores, items, cr_names, n_form)
        names = [n for n, _s, _k in labels]
        tried = []
        for c in COVARIANCE_WEIGHTS:  # the weight on the filter's own covariance: the most items in the band,
            fitted, cov = fit_interval(traces, names, n_form.for_form(form), covariance=c)  # leave-one-log-out
            tried.append((int(np.sum((np.asarray(cov["held_out"]) >= COVERAGE_BAND[0])
                                     & (np.asarray(cov["held_out"]) <= COVERAGE_BAND[1]))), c, fitted, cov))
            print("interval", form, c, tried[-1][0], fitted, flush=True)
        _n, _c, fitted, cov = max(tried, key=lambda x: (x[0], x[1]))
        updates.update({prefix + k: v for k, v in fitted.items()})
        lines = interval_section(fitted, cov, labels)
        lines[0] = f"{lines[0]}, bicycle form `{form}` (settings {prefix or 'interval_'}*)"
        lines.insert(2, "Weights on the covariance tried (items in 0.90-0.97 leave-one-log-out): "
                        + ", ".join(f"{c:g}: {k}" for k, c, _f, _cv in tried) + ".\n")
        section += lines + [""]
    return updates, section


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store-dir", required=True, help="where the leave-vehicles-out store is (built if absent)")
    p.add_argument("--out", required=True, help="markdown file with the fitted settings and the search")
    p.add_argument("--passes", type=int, default=1)
    p.add_argument("--search-only", nargs="+", metavar="NAME=V1,V2",
                   help="step 2 alone from the shipped FusedNoise defaults over these settings only (coordinate "
                        "descent, the same objective); writes its table to --out, the shipped fit untouched")
    p.add_argument("--start", nargs="+", metavar="NAME=V", help="--search-only: start from these settings")
    p.add_argument("--interval-only", action="store_true",
                   help="only step 4 with the shipped FusedNoise defaults; rewrites the settings block and the "
                        "interval section of --out")
    args = p.parse_args()
    warnings.simplefilter("ignore")
    store_dir = Path(args.store_dir)
    base, healed = store_dir / "base", store_dir / "healed_manifold"
    if not (base / "_manifest.json").exists():
        build_reference(base, LibrarySpec(vehicles=STORE_VEHICLES), progress=False)
    if not (healed / "_manifest.json").exists():  # the store-side vehicle's harsh manifold, as `velheal demo` heals
        run_sweep(SweepSpec(vehicle=SWEEP_VEHICLE), store_dir / "sweep", workers=1, progress=False)
        heal(base, [store_dir / "sweep"], healed)
    stores = {"base": ReferenceStore.load(base), "healed_manifold": ReferenceStore.load(healed)}
    t0 = time.perf_counter()
    cr = commonroad_fit_logs(store_dir / "commonroad_fit")
    runs = fit_runs()
    items = ([(n, f, v, s) for s in stores for n, f, v in cr]
             + [(n, f, v, "healed_manifold") for n, f, v in runs])
    print(f"{len(cr)} CommonRoad fit logs, {len(runs)} simulator runs in {time.perf_counter() - t0:.0f} s",
          flush=True)
    cr_names = {n for n, _f, _v in cr}
    if args.search_only:
        start = {k: v[0] for k, v in _parse_search(args.start).items()} if args.start else None
        search_only(stores, items, _parse_search(args.search_only), Path(args.out), len(cr), len(runs), start)
        return
    if args.interval_only:
        updates, section = fit_intervals(stores, items, cr_names, FusedNoise())
        noise = replace(FusedNoise(), **updates)
        _rewrite(Path(args.out), noise, section)
        print(args.out)
        return
    noise = replace(FusedNoise(), kernel_feed_filter=False)
    ests = {s: FusedEstimator("nw", noise=noise).fit(st) for s, st in stores.items()}
    best_of = best_single(items, {s: e.kernel_ for s, e in ests.items()})
    c, pw = kernel_error_model([trace(ests[s], f, v) for _n, f, v, s in items])
    print(f"kernel error model: RMS error = {c:.3g} x distance^{pw:.2f}", flush=True)
    noise = replace(noise, kernel_distance_mps=float(f"{c:.3g}"), kernel_distance_power=round(pw, 2),
                    kernel_count_mps=0.0, p0_stiffness=0.3, q_stiffness_rts=0.003)
    search = {"p0_stiffness": (0.0, 0.15, 0.3, 0.5),
              "kernel_feed_filter": (True, False),
              "kernel_distance_mps": tuple(float(f"{noise.kernel_distance_mps * m:.3g}") for m in DISTANCE_FACTORS),
              **SEARCH}
    log = []

    def evaluate(n: FusedNoise) -> dict:
        for e in ests.values():
            e.noise = n
        return score(ests, items, best_of)

    best = evaluate(noise)
    log.append(("start", "", best))
    print("start", best, flush=True)
    for _ in range(args.passes):
        noise, best = coordinate_descent(noise, best, search, evaluate, log)
    # GPR inside: the weight of its own predictive standard deviation, on the CommonRoad items (GPR is slow)
    cr_items = [(i, it) for i, it in enumerate(items) if it[0] in {n for n, _f, _v in cr}]
    gpr = {s: FusedEstimator("gpr", noise=noise).fit(st) for s, st in stores.items()}
    sub, sub_best = [it for _i, it in cr_items], [best_of[i] for i, _it in cr_items]
    gpr_log = []
    best_gpr = None
    for value in GPR_GAINS:
        cand = replace(noise, kernel_gpr_gain=value)
        for e in gpr.values():
            e.noise = cand
        s = score(gpr, sub, sub_best)
        gpr_log.append(("kernel_gpr_gain (fused-gpr, CommonRoad items)", value, s))
        print(f"  gpr gain {value}: {s}", flush=True)
        if best_gpr is None or s["objective"] < best_gpr[1]["objective"]:
            best_gpr = (value, s)
    noise = replace(noise, kernel_gpr_gain=best_gpr[0])
    log += gpr_log
    updates, interval_lines = fit_intervals(stores, items, cr_names, noise)
    noise = replace(noise, **updates)
    best = evaluate(noise)
    print("final", noise.describe(), best, flush=True)
    lines = ["# Fused estimator noise settings, fitted on simulator data (tools/fit_fused_noise.py)", "",
             f"Stores: base library of {', '.join(STORE_VEHICLES)}, and it healed with the {SWEEP_VEHICLE} sweep. "
             f"Fit items: {len(cr)} noisy CommonRoad multi-body logs made for the fit only "
             f"(`commonroad_fit_maneuvers`: other maneuvers, speeds and frictions than the shipped, development "
             f"and held-out calibration logs) on both stores, and {len(runs)} noisy simulator runs of "
             f"{', '.join(FIT_VEHICLES)} (library maneuvers, seed 11, every 4th; flicks at 50/80 kph, mu 0.6/0.9; "
             f"axle stiffness x U({1 - STIFFNESS_ERROR:g}, {1 + STIFFNESS_ERROR:g}) against the filter's model) on "
             "the healed store. No shipped log, development log or real log is read.", "",
             f"Kernel confidence (NW), fitted first on the kernel's own errors: RMS error = {c:.3g} x d^{pw:.2f}, "
             "d the mean distance of its nearest store rows in ellipsoid radii (equal-count bins of all fit "
             "samples, log-log least squares); the search below then scales it as a filter weight.", "",
             "Objective: mean over the fit items of fused vy RMSE / the best of `kf` and NW on that item, "
             f"+ {VX_WEIGHT:g} x mean vx RMSE / {VX_TARGET_MPS:g} m/s.", "", "Fitted settings:", "", "```",
             *[f"{k} = {v!r}" for k, v in asdict(noise).items()], "```", "",
             f"Fit-set figures: vy RMSE {best['vy']:.4f} m/s, vy / best single {best['ratio']:.3f} (worst "
             f"{best['worst_ratio']:.2f}), vx RMSE {best['vx']:.4f} m/s; the vy interval: below.", "",
             "Search (coordinate descent, kept when the objective falls):", "",
             "| setting | value | vy RMSE | vy / best | worst | vx RMSE | objective |", "|---|---|---|---|---|---|---|",
             *[f"| {n} | {v} | {s['vy']:.4f} | {s['ratio']:.3f} | {s['worst_ratio']:.2f} | {s['vx']:.4f} | "
               f"{s['objective']:.4f} |" for n, v, s in log], "", *interval_lines]
    Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(args.out)


def _parse_search(specs: list[str]) -> dict:
    """``NAME=V1,V2`` -> {NAME: (V1, V2)}, each value of the setting's type (``inf`` allowed where it is)."""
    base, out = FusedNoise(), {}
    for spec in specs:
        name, _sep, values = spec.partition("=")
        if not hasattr(base, name) or not values:
            raise SystemExit(f"--search-only: {spec!r} is not NAME=V1,V2 with NAME a FusedNoise setting")
        kind = type(getattr(base, name))
        out[name] = tuple((v == "true") if kind is bool else v if kind is str else kind(float(v))
                          for v in values.split(","))
    return out


def search_only(stores: dict, items, search: dict, out: Path, n_cr: int, n_runs: int, start: dict | None = None
                ) -> FusedNoise:
    """Coordinate descent over ``search`` from the shipped defaults (with ``start`` applied) with the step-2
    objective; a markdown table."""
    noise = replace(FusedNoise(), **(start or {}))
    ests = {s: FusedEstimator("nw", noise=noise).fit(st) for s, st in stores.items()}
    best_of = best_single(items, {s: e.kernel_ for s, e in ests.items()})

    def evaluate(n: FusedNoise) -> dict:
        for e in ests.values():
            e.noise = n
        return score(ests, items, best_of)

    best = evaluate(noise)
    log = [("shipped defaults" + (f" with {start}" if start else ""), "", best)]
    print("start", best, flush=True)
    noise, best = coordinate_descent(noise, best, search, evaluate, log)
    changed = {k: getattr(noise, k) for k in search if getattr(noise, k) != getattr(FusedNoise(), k)}
    lines = ["# Fused noise: a restricted search from the shipped defaults (tools/fit_fused_noise.py --search-only)",
             "", f"Fit items as in `fused_noise_fit.md`: {n_cr} CommonRoad fit logs on both stores and {n_runs} "
             "simulator runs on the healed store; the same objective (mean fused vy RMSE / best of kf and NW, "
             f"+ {VX_WEIGHT:g} x mean vx RMSE / {VX_TARGET_MPS:g} m/s). Searched: "
             + ", ".join(f"{k} in {v}" for k, v in search.items()) + ".", "",
             f"Chosen: {changed or 'the shipped defaults'}; objective {best['objective']:.4f}.", "",
             "| setting | value | vy RMSE | vy / best | worst | vx RMSE | objective |", "|---|---|---|---|---|---|---|",
             *[f"| {n} | {v} | {sc['vy']:.4f} | {sc['ratio']:.3f} | {sc['worst_ratio']:.2f} | {sc['vx']:.4f} | "
               f"{sc['objective']:.4f} |" for n, v, sc in log]]
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(out)
    return noise


def _rewrite(path: Path, noise: FusedNoise, section: list[str]) -> None:
    """``--interval-only``: the settings block of ``path`` from ``noise``, its interval section replaced (appended
    when absent), the rest of the file (the earlier steps' search) kept."""
    text = path.read_text(encoding="utf-8")
    head, _sep, _old = text.partition(INTERVAL_HEADING)
    start = head.index("```\n") + 4
    end = head.index("```", start)
    head = head[:start] + "".join(f"{k} = {v!r}\n" for k, v in asdict(noise).items()) + head[end:]
    head = re.sub(r"; vy 95 % coverage per item \(interval settings:[^\n]*", "; the vy interval: below.", head)
    path.write_text(head.rstrip("\n") + "\n\n" + "\n".join(section) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
