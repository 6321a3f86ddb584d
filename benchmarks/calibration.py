"""Fidelity after calibration (issue 10 item 4): the shipped CommonRoad logs and held-out CommonRoad logs.

Run: ``.venv/bin/python -m benchmarks.calibration`` (needs ``pip install '.[logs]'`` for the held-out logs;
without it only the shipped logs are used). Writes ``benchmarks/results/calibration.md``.

* per log: calibrate on the log itself (its noisy variant; measured channels only), replay it at its own
  friction before (the sidecar's car) and after (the calibrated car): yaw-rate and ay relative RMS, and the vy
  correlation and standard-deviation ratio against the log's ground truth (vy never enters the fit);
* cross-log: per car, calibrate on its step steer and lane change at mu 1 (one shipped, one generated), then
  replay every other log of that car at its own friction and compare with that log's own per-log fit.

The held-out logs are generated here with ``tools.commonroad_logs`` (other maneuvers and speeds than the
shipped ones) into ``out/calibration_logs`` and were never used to design the calibration.
"""

from __future__ import annotations

import os
import time
from functools import partial
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np
import pandas as pd

from velheal.models.logio import LoggedTest, data_root, read_log
from velheal.pipelines.calibrate import SELECT, replay_kinematic_residual
from velheal.sim.calibrate import RESTRICTED_FITS
from velheal.sim.calibrate import calibrate as _calibrate
from velheal.sim.calibrate import friction_lower_bound
from velheal.sim.regen import regenerate
from velheal.sim.simulator import StopConditions

HERE = Path(__file__).parent
GEN = HERE.parent / "out" / "calibration_logs"
TARGETS = {"yaw_rel": 0.08, "ay_rel": 0.10, "vy_corr": 0.97, "vy_std": (0.85, 1.15)}


def held_out_maneuvers():
    from tools import commonroad_logs as cr

    M = cr.Maneuver
    return [
        M("ho_bmw_dlc_100kph", 2, 1.0, 12.0, "double lane change at 100 kph", "held out",
          "BMW 320i at 100 kph, dry, 25 deg pulses", swa_deg=cr._dlc(25.0, 2.0, 1.1, 1.0),
          speed_kph=cr._const(100.0)),
        M("ho_bmw_sine_80kph", 2, 1.0, 12.0, "sine steer at 80 kph", "held out",
          "BMW 320i at 80 kph, dry, 40 deg 0.7 Hz sine", swa_deg=lambda t: 40.0 * cr.tapered_sine(t, 2.0, 8.0, 0.7),
          speed_kph=cr._const(80.0)),
        M("ho_vanagon_step_70kph", 3, 1.0, 12.0, "step steer at 70 kph", "held out",
          "VW Vanagon at 70 kph, dry, 40 deg step at 2 s released at 8 s",
          swa_deg=lambda t: 40.0 * (cr.smooth_step(t, 2.0, 0.35) - cr.smooth_step(t, 8.0, 0.5)),
          speed_kph=cr._const(70.0)),
        M("ho_vanagon_sine_60kph", 3, 1.0, 12.0, "sine steer at 60 kph", "held out",
          "VW Vanagon at 60 kph, dry, 50 deg 0.5 Hz sine", swa_deg=lambda t: 50.0 * cr.tapered_sine(t, 2.0, 8.0, 0.5),
          speed_kph=cr._const(60.0)),
    ]


def generated_logs() -> list[Path]:
    try:
        from tools import commonroad_logs as cr
        from velheal.models.sensors import SensorNoise

        cr._vehiclemodels()
    except Exception as exc:  # the optional extra is missing: say so, use the shipped logs only
        print(f"held-out logs skipped: {exc}")
        return []
    out = []
    for m in held_out_maneuvers():
        noisy = GEN / f"{m.name}_noisy.parquet"
        if not noisy.exists():
            cr.write_maneuver(m, GEN, SensorNoise())
        out.append(noisy)
    return out


def replay_metrics(test: LoggedTest, vehicle, mu: float | None = None, truth: LoggedTest | None = None) -> dict:
    """Replay ``test`` on ``vehicle`` at ``mu`` (default: the log's own friction), its swa and speed as the inputs;
    relative RMS of r and ay against ``truth`` (the clean log: what the car did; default ``test``) and against
    ``test``'s measured channels (``*_meas``: sensor noise included), vy agreement with the truth."""
    t = LoggedTest(test.frame, vehicle, test.test, test.metadata, test.path)
    mu = mu if mu is not None else (test.mu if test.mu is not None else 1.0)
    res = regenerate(t, [mu], StopConditions.none())[0]
    ref = truth if truth is not None else test
    n = min(len(res.frame), len(test.frame), len(ref.frame))
    sim, log, meas = res.frame.iloc[:n], ref.frame.iloc[:n], test.frame.iloc[:n]

    def rel(c, against):
        return float(np.sqrt(np.mean((sim[c].to_numpy() - against[c].to_numpy()) ** 2))
                     / np.sqrt(np.mean(against[c].to_numpy() ** 2)))

    vy_s, vy_l = sim["vy"].to_numpy(), log["vy"].to_numpy()
    return {"yaw_rel": rel("yaw_rate", log), "ay_rel": rel("ay", log), "yaw_rel_meas": rel("yaw_rate", meas),
            "ay_rel_meas": rel("ay", meas), "vy_corr": float(np.corrcoef(vy_s, vy_l)[0, 1]),
            "vy_std": float(np.std(vy_s) / np.std(vy_l)), "status": res.status, "n": n, "n_log": len(test.frame)}


def clean_twin(noisy: Path) -> LoggedTest | None:
    """The clean log beside a ``*_noisy`` one (the same run without sensor noise), if it is there."""
    clean = noisy.with_name(noisy.name.replace("_noisy.parquet", ".parquet"))
    return read_log(clean, require=["vx", "vy"]) if clean.exists() else None


def noise_floor(test: LoggedTest, truth: LoggedTest | None, channel: str) -> float:
    """The relative RMS of the sensor noise alone on ``channel`` (measured against clean): what even a perfect
    simulator scores against the measured channel."""
    if truth is None:
        return float("nan")
    n = min(len(test.frame), len(truth.frame))
    a, b = test.frame[channel].to_numpy()[:n], truth.frame[channel].to_numpy()[:n]
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b ** 2)))


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--at-bound", choices=("keep", "prior"), default="keep", help="calibrate(at_bound=...)")
    ap.add_argument("--select", choices=SELECT, default="kinematic", help="how the fit kept is chosen "
                    "(as `velheal calibrate --select`)")
    ap.add_argument("--report", default=str(HERE / "results" / "calibration.md"), help="report to write")
    ap.add_argument("--coupling", type=float, default=None,
                    help="calibrate every car with its combined_slip_coupling held at this value (default: the "
                         "sidecar's, 1); 'before' stays the sidecar's car")
    args = ap.parse_args()
    with_coupling = (lambda v: v) if args.coupling is None else (
        lambda v: v.replace(combined_slip_coupling=args.coupling))
    calibrate = partial(_calibrate, at_bound=args.at_bound,
                        restricted=() if args.select == "single" else RESTRICTED_FITS,
                        score=replay_kinematic_residual if args.select == "kinematic" else None)
    shipped = sorted(p for p in (data_root() / "logs").glob("*_noisy.parquet"))
    logs = shipped + generated_logs()
    tests = {p.name.removesuffix("_noisy.parquet"): read_log(p, require=["vx", "vy"]) for p in logs}
    truths = {p.name.removesuffix("_noisy.parquet"): clean_twin(p) for p in logs}
    rows, params, per_log_car = [], [], {}
    t_all = time.perf_counter()
    for name, test in tests.items():
        prior = test.vehicle
        t0 = time.perf_counter()
        cal = calibrate([test], with_coupling(prior))
        wall = time.perf_counter() - t0
        per_log_car[name] = cal.vehicle
        truth = truths[name]
        before, after = replay_metrics(test, prior, truth=truth), replay_metrics(test, cal.vehicle, cal.mu, truth)
        rows.append({"log": name, "car": prior.name.removeprefix("CommonRoad "), "mu": test.mu, "mu_after": cal.mu,
                     "held_out": name.startswith("ho_"),
                     **{f"{k}_before": before[k] for k in ("yaw_rel", "ay_rel", "vy_corr", "vy_std")},
                     **{f"{k}_after": after[k] for k in ("yaw_rel", "ay_rel", "vy_corr", "vy_std")},
                     "yaw_rel_meas_after": after["yaw_rel_meas"], "ay_rel_meas_after": after["ay_rel_meas"],
                     "yaw_noise": noise_floor(test, truth, "yaw_rate"), "ay_noise": noise_floor(test, truth, "ay"),
                     "fitted": ", ".join(cal.fitted) or "-",
                     "held_by_fit": (cal.fits[0].held.removeprefix("c_alpha_").removesuffix("_n_per_rad") or "-")
                     if cal.fits else "-", "calib_s": wall})
        for p in cal.parameters:
            if p.identifiable or p.key == "mu":
                params.append({"log": name, "parameter": p.key, "prior": p.prior, "value": p.value,
                               "ratio": p.value / p.prior if p.prior else float("nan"),
                               "sigma": p.sigma, "identifiable": p.identifiable,
                               "lower_bound": p.lower_bound})
        print(f"{name}: {rows[-1]['fitted']} ({wall:.1f} s); yaw {before['yaw_rel']:.3f} -> {after['yaw_rel']:.3f}, "
              f"ay {before['ay_rel']:.3f} -> {after['ay_rel']:.3f}, vy corr {before['vy_corr']:.3f} -> "
              f"{after['vy_corr']:.3f}, vy std {before['vy_std']:.2f} -> {after['vy_std']:.2f}", flush=True)
    table = pd.DataFrame(rows)

    # cross-log: calibrated on a step steer and a lane change of the car at mu 1, replayed on its other logs
    cross_rows = []
    sets = {"BMW 320i": ["lat2_step_steer_70kph", "ho_bmw_dlc_100kph"],
            "VW Vanagon": ["ho_vanagon_step_70kph", "lat1_dlc_85kph_dry"]}
    for car, names in sets.items():
        names = [n for n in names if n in tests]
        if len(names) < 1:
            continue
        cal = calibrate([tests[n] for n in names], with_coupling(tests[names[0]].vehicle))
        print(f"cross-log {car}: calibrated on {names}: {', '.join(cal.fitted)}", flush=True)
        for p in cal.parameters:
            if p.identifiable:
                params.append({"log": " + ".join(names), "parameter": p.key, "prior": p.prior, "value": p.value,
                               "ratio": p.value / p.prior if p.prior else float("nan"), "sigma": p.sigma,
                               "identifiable": True,
                               "lower_bound": p.lower_bound})
        for other, test in tests.items():
            if other in names or test.vehicle.name.removeprefix("CommonRoad ") != car:
                continue
            m = replay_metrics(test, cal.vehicle, truth=truths[other])
            own = table.set_index("log").loc[other]
            cross_rows.append({"car": car, "calibrated_on": " + ".join(names), "replayed": other, "mu": test.mu,
                               "yaw_rel": m["yaw_rel"], "yaw_rel_own_fit": own["yaw_rel_after"],
                               "yaw_ratio": m["yaw_rel"] / own["yaw_rel_after"], "ay_rel": m["ay_rel"],
                               "ay_rel_own_fit": own["ay_rel_after"], "ay_ratio": m["ay_rel"] / own["ay_rel_after"],
                               "vy_corr": m["vy_corr"], "vy_std": m["vy_std"]})
    cross = pd.DataFrame(cross_rows)

    # friction with the truth hidden: logs that reach at least 85 % of their road's friction, calibrated with
    # the sidecar's mu removed (prior DEFAULT_MU = 1.0); the estimate against the log's own mu
    friction_rows = []
    for name, test in tests.items():
        peak = friction_lower_bound(test.frame)
        if test.mu is None or peak < 0.85 * test.mu:
            continue
        blind = LoggedTest(test.frame, test.vehicle, {k: v for k, v in test.test.items() if k != "mu"},
                           test.metadata, test.path)
        cal = calibrate([blind], with_coupling(test.vehicle))
        mu = next(p for p in cal.parameters if p.key == "mu")
        friction_rows.append({"log": name, "true_mu": test.mu, "prior": mu.prior, "identifiable": mu.identifiable,
                              "value": mu.value, "sigma": mu.sigma, "lower_bound": mu.lower_bound,
                              "error": mu.value - test.mu, "fitted": ", ".join(cal.fitted) or "-"})
        print(f"friction blind {name}: {friction_rows[-1]}", flush=True)
    friction = pd.DataFrame(friction_rows)
    ptable = pd.DataFrame(params)
    total = time.perf_counter() - t_all
    write_report(table, ptable, cross, friction, total, Path(args.report), args.at_bound, args.select,
                 args.coupling)


def _met(table: pd.DataFrame, suffix: str) -> dict:
    lo, hi = TARGETS["vy_std"]
    return {"yaw": int((table[f"yaw_rel_{suffix}"] <= TARGETS["yaw_rel"]).sum()),
            "ay": int((table[f"ay_rel_{suffix}"] <= TARGETS["ay_rel"]).sum()),
            "vy_corr": int((table[f"vy_corr_{suffix}"] >= TARGETS["vy_corr"]).sum()),
            "vy_std": int(table[f"vy_std_{suffix}"].between(lo, hi).sum())}


def write_report(table: pd.DataFrame, ptable: pd.DataFrame, cross: pd.DataFrame, friction: pd.DataFrame,
                 total_s: float, out: Path, at_bound: str = "keep", select: str = "kinematic",
                 coupling: float | None = None) -> None:
    try:
        import tabulate  # noqa: F401  (pandas' to_markdown needs it)

        fmt = lambda df: df.to_markdown(index=False, floatfmt=".3f")
    except ImportError:
        fmt = lambda df: "```\n" + df.to_string(index=False, float_format=lambda x: f"{x:.3f}") + "\n```"
    n = len(table)
    b, a = _met(table, "before"), _met(table, "after")
    lines = [
        "# Calibration: fidelity before and after (`velheal calibrate`, issue 10)",
        "",
        *([f"Every car calibrated with `combined_slip_coupling` held at {coupling:g} (`--coupling`); 'before' is "
           "the sidecar's car (coupling 1).", ""] if coupling is not None else []),
        "Made by `benchmarks/calibration.py`. Each log's noisy variant is calibrated on itself from its measured "
        "channels (yaw rate, ay, ax, four wheel speeds; swa and vx as the replay's inputs; never vy), then "
        "replayed on the sidecar's car at the log's friction `mu` (before) and on the calibrated car at the "
        "calibrated friction `mu_after` (after: the sidecar's `mu` unless the calibration identified friction, "
        "or raised it to what the log proves). "
        "vy columns compare the replay's lateral velocity with the log's ground truth, which the fit never saw. "
        "`yaw_rel` and `ay_rel` compare the replay with the clean twin of the log (the same run without sensor "
        "noise: what the car did); `*_meas_after` with the measured (noisy) channels the fit saw, and "
        "`yaw_noise`, `ay_noise` are the sensor noise alone relative to the clean signal, which no simulator can "
        "go below on the measured channels (lat5's ay 0.106 and lon3's 0.162 lie above the 0.10 target). "
        "Logs `ho_*` are held out: generated with the CommonRoad multi-body model for this check only. "
        "The simulator has issue 10's form (roll centres, reference point, a 2 ms steering lag, Fiala shape and "
        "load sensitivity); the CommonRoad sidecars state their reference point (the sprung-mass CG), and the "
        "yaw inertia is held at the sidecar's value (`calibrate`'s default, `--free yaw_inertia_kgm2` fits it).",
        "",
        f"Targets (issue 10 item 4): yaw-rate relative RMS <= {TARGETS['yaw_rel']}, ay <= {TARGETS['ay_rel']}, "
        f"vy correlation >= {TARGETS['vy_corr']}, vy std ratio {TARGETS['vy_std'][0]}-{TARGETS['vy_std'][1]}.",
        "",
        f"Logs meeting each target, of {n}: yaw rate {b['yaw']} before, {a['yaw']} after; ay {b['ay']} -> "
        f"{a['ay']}; vy correlation {b['vy_corr']} -> {a['vy_corr']}; vy std ratio {b['vy_std']} -> "
        f"{a['vy_std']}.",
        "",
        "## Per log",
        "",
        fmt(table.drop(columns=["held_out"])),
        "",
        "## Parameters (identifiable ones, and friction always)",
        "",
        "`ratio` = value / prior. A parameter not listed for a log was not identifiable on it and kept its prior.",
        "",
        fmt(ptable),
        "",
        "## Cross-log",
        "",
        "Calibrated on one car's step steer and lane change (mu 1), replayed on that car's other logs at their "
        "own friction; `*_ratio` = cross-log relative RMS / the replayed log's own per-log fit (target <= 1.5).",
        "",
        fmt(cross) if len(cross) else "(no cross-log sets available)",
        "",
        "## Friction with the truth hidden",
        "",
        "Logs whose peak use of the friction circle reaches at least 85 % of their road's friction, calibrated "
        "again with the sidecar's `mu` removed (prior 1.0). `value` is the fitted friction when identifiable, "
        "otherwise the prior (raised to `lower_bound` when the log proves more); `error` = value - true mu "
        "(target: within 0.1 where identifiable).",
        "",
        fmt(friction) if len(friction) else "(no log near its friction limit)",
        "",
        f"Total time of this benchmark: {total_s:.0f} s (2-core machine shared with other work).",
        "",
    ]
    lines.insert(1, f"\n`calibrate(at_bound={at_bound!r})`: a parameter the fit presses to its bound "
                    + ("keeps the bound." if at_bound == "keep" else "returns to its prior, the rest refitted.")
                    + f" `--select {select}`: " + {
                        "kinematic": "fits with every candidate free and with each axle's stiffness held; the car "
                                     "whose replayed vy best obeys the log's a_y - r v_x is kept (`held_by_fit`).",
                        "cost": "the same fits, the lowest least-squares cost kept (`held_by_fit`).",
                        "single": "one fit, every candidate free."}[select])
    out.write_text("\n".join(lines), encoding="utf-8")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
