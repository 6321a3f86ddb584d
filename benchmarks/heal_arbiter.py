"""Healing that does no harm (issue 11): the base store's estimate unless a healed store's agrees better with the
car's kinematics (``velheal.estimator.arbiter``). Settings chosen on development logs only, then reported on the
shipped logs and the held-out CommonRoad logs with those settings.

    python -m benchmarks.heal_arbiter --demo out/demo --dev DEV_LOGS_DIR --out benchmarks/results/heal_arbiter.md \
        [--fused]   # also the fused filter with the arbiter inside, against fused on the base store

``--demo``: a ``velheal demo`` folder (its stores, and the held-back step steer in ``eval_logs``); ``--dev``: the
logs of ``python -m tools.dev_logs DIR`` (other cars, maneuvers and frictions). Each candidate store's estimate is
computed once per log and method (it does not depend on the choice); the settings grid applies the batch rule
(``arbitrate``) to them; the reported table runs :class:`StoreArbiter` itself with every healed store at once,
and checks that its choices equal the batch rule's.
"""

from __future__ import annotations

import argparse
import itertools
import math
from pathlib import Path

import numpy as np
import pandas as pd

from velheal.estimator import KernelEstimator, ReferenceStore
from velheal.estimator.arbiter import ArbiterSettings, StoreArbiter, arbitrate, kinematic_rate
from velheal.healing.constants import vehicle_constants
from velheal.models.logio import data_root, read_log

HEALED = ("healed_regen", "healed_regen_thesis", "healed_manifold", "healed_calibrated", "healed_calibrated_regen")
METHODS = ("nw", "gpr")
SHIPPED = ("lat1_dlc_85kph_dry", "lat2_step_steer_70kph", "lat3_low_speed_step_steer_wet",
           "lat4_harsh_steer_ice_lt20kph", "lat5_low_speed_harsh_steer_wet", "lat6_flick_80kph",
           "lon1_wide_speed_range", "lon2_dlc_mu06", "lon3_accel_brake_steer_mu06")
GRID = {"window_s": (0.5, 1.0), "tau_s": (2.0, 5.0, 10.0, 20.0), "ratio": (1.0, 0.8, 0.6, 0.5)}
HARM = 1.10  # a row is harmed when its estimate is more than 10 % worse than the base store's


def rmse(e: np.ndarray, truth: np.ndarray) -> float:
    ok = np.isfinite(e) & np.isfinite(truth)
    return float(np.sqrt(np.mean((e[ok] - truth[ok]) ** 2)))


def candidates(tests, stores: dict[str, ReferenceStore]) -> dict:
    """(log, method) -> (estimates (n, c), valid (n, c), rate (n,), truth (n,)), column 0 the base store."""
    out = {}
    for method in METHODS:
        fitted = {name: KernelEstimator("vy", method).fit(s) for name, s in stores.items()}
        for test in tests:
            v = vehicle_constants(test.vehicle)
            frames = [est.predict(test.frame, v) for est in fitted.values()]
            out[(test.name, method)] = (np.column_stack([f["estimate"].to_numpy(float) for f in frames]),
                                        np.column_stack([f["valid"].to_numpy(bool) for f in frames]),
                                        kinematic_rate(test.frame, v.wheel_radius_m),
                                        test.frame["vy"].to_numpy(float))
        print(f"candidates: {method} done", flush=True)
    return out


def pair_rows(cands: dict, names: list[str], settings: ArbiterSettings) -> pd.DataFrame:
    """Per log, method and healed store: base, healed and arbitrated (base against that store alone) RMSE."""
    rows = []
    for (log, method), (E, V, rate, truth) in cands.items():
        for j, name in enumerate(names[1:], start=1):
            chosen, _ = arbitrate(E[:, [0, j]], V[:, [0, j]], rate, settings)
            arb = np.where(chosen == 1, E[:, j], E[:, 0])
            rows.append({"log": log, "method": method, "store": name, "base": rmse(E[:, 0], truth),
                         "healed": rmse(E[:, j], truth), "arbitrated": rmse(arb, truth),
                         "healed_share": float(np.mean(chosen == 1))})
    t = pd.DataFrame(rows)
    t["best"] = t[["base", "healed"]].min(axis=1)
    return t


def density_rows(tests, cands: dict, base: ReferenceStore, names: list[str], k: int = 20, q: float = 0.9,
                 seed: int = 0) -> pd.DataFrame:
    """Where the harm is: per log, the share of samples in a dense part of the base store (their k-th nearest base
    row, in the base NW space's measured axes, nearer than the q-quantile of the base rows' own k-th nearest
    distance, :mod:`velheal.healing.admission`), and per method and healed store the largest |healed - base| there
    and the RMSE with the base estimate put back on those samples."""
    from velheal.healing.admission import DensitySpace, kth_distance

    space = DensitySpace.of(base, "vy")
    probe = np.random.default_rng(seed).choice(len(space.Z), size=min(20000, len(space.Z)), replace=False)
    threshold = float(np.quantile(kth_distance(space.tree, space.Z[np.sort(probe)], k, exclude_self=True), q))
    rows = []
    for test in tests:
        r = ReferenceStore.rows_of(test.frame, vehicle_constants(test.vehicle), test=test.name)
        dense = kth_distance(space.tree, space.scaled(r), k, exclude_self=False) <= threshold
        for method in METHODS:
            E, _, _, truth = cands[(test.name, method)]
            for j, name in enumerate(names[1:], start=1):
                diff = np.abs(E[dense, j] - E[dense, 0])
                rows.append({"log": test.name, "method": method, "store": name, "dense share": float(dense.mean()),
                             "max |healed - base| dense": float(diff.max()) if diff.size else math.nan,
                             "healed": rmse(E[:, j], truth),
                             "healed, base on dense": rmse(np.where(dense, E[:, 0], E[:, j]), truth)})
    return pd.DataFrame(rows)


def fused_section(t: pd.DataFrame, md) -> list[str]:
    """The report's lines for :func:`fused_rows`: harm and kept healing per group and kernel, then the rows."""
    lines = ["## The fused filter with the arbiter inside (`FusedEstimator.fit(base, [healed])`)", "",
             "The same settings, not refitted: the kernel's vy that the filter takes is the base store's unless the "
             "healed store's follows the kinematics better. Against the fused filter on the base store:", ""]
    for (group, kernel), g in t.groupby(["logs", "kernel"], sort=False):
        big = g[g["healed"] <= 0.5 * g["base"]]
        lines.append(f"- {group}, fused-{kernel}: rows more than 10 % worse than on base: healed alone "
                     f"{int((g['healed'] > HARM * g['base']).sum())} of {len(g)}, arbitrated "
                     f"{int((g['arbitrated'] > HARM * g['base']).sum())} (arbitrated / base: worst "
                     f"{(g['arbitrated'] / g['base']).max():.3f}); rows that healing at least halves: {len(big)}"
                     + (f", arbitrated / base there median {(big['arbitrated'] / big['base']).median():.2f} "
                        f"(alone {(big['healed'] / big['base']).median():.2f})" if len(big) else ""))
    return [*lines, "", md(t), ""]


def objective(t: pd.DataFrame) -> tuple[int, float]:
    """Rows harmed (arbitrated > 1.1 x base) first, then the mean log-ratio to the better of base and healed."""
    return int((t["arbitrated"] > HARM * t["base"]).sum()), float(np.mean(np.log(t["arbitrated"] / t["best"])))


def summary(t: pd.DataFrame) -> str:
    harmed_h = int((t["healed"] > HARM * t["base"]).sum())
    harmed_a = int((t["arbitrated"] > HARM * t["base"]).sum())
    healed = t[t["healed"] <= 0.5 * t["base"]]
    kept = healed["arbitrated"] / healed["base"]
    return (f"rows more than 10 % worse than the base store: healed {harmed_h} of {len(t)}, arbitrated {harmed_a}; "
            f"rows that healing at least halves ({len(healed)}): arbitrated / base median "
            f"{kept.median():.2f}, worst {kept.max():.2f} (healed alone: median "
            f"{(healed['healed'] / healed['base']).median():.2f})")


def per_store(t: pd.DataFrame) -> pd.DataFrame:
    """Per healed store: its rows, how many of them it harms alone and arbitrated (> 1.1 x base)."""
    return pd.DataFrame([{"store": name, "rows": len(g), "harmed alone": int((g["healed"] > HARM * g["base"]).sum()),
                          "harmed arbitrated": int((g["arbitrated"] > HARM * g["base"]).sum())}
                         for name, g in t.groupby("store", sort=False)])


def fused_rmse(est, test) -> float:
    """vy RMSE of a fitted fused estimator on a logged test (its axle stiffnesses from the sidecar)."""
    out = est.predict(test.frame, vehicle_constants(test.vehicle),
                      axle_stiffness_n_per_rad=test.vehicle.axle_cornering_stiffness)
    return rmse(out["estimate"].to_numpy(float), test.frame["vy"].to_numpy(float))


def fused_rows(groups: dict, stores: dict[str, ReferenceStore]) -> pd.DataFrame:
    """The fused filter (each kernel) on the base store, on each healed store alone, and with the base and that
    store arbitrated inside it (``FusedEstimator.fit(base, [healed])``), per group of logs."""
    from velheal.estimator.fused import FusedEstimator

    rows = []
    for kernel in METHODS:
        on_base = FusedEstimator(kernel).fit(stores["base"])
        alone = {n: FusedEstimator(kernel).fit(stores[n]) for n in HEALED}
        arbitrated = {n: FusedEstimator(kernel).fit(stores["base"], [stores[n]]) for n in HEALED}
        for group, tests in groups.items():
            for test in tests:
                b = fused_rmse(on_base, test)
                rows += [{"logs": group, "kernel": kernel, "log": test.name, "store": n, "base": b,
                          "healed": fused_rmse(alone[n], test), "arbitrated": fused_rmse(arbitrated[n], test)}
                         for n in HEALED]
        print(f"fused: {kernel} done", flush=True)
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demo", required=True, type=Path)
    p.add_argument("--dev", required=True, type=Path)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--fused", action="store_true", help="also the fused filter with the arbiter inside (4 min)")
    args = p.parse_args(argv)
    stores = {"base": ReferenceStore.load(args.demo / "stores" / "base")}
    stores |= {n: ReferenceStore.load(args.demo / "stores" / n) for n in HEALED}
    names = list(stores)
    dev = [read_log(f) for f in sorted(args.dev.glob("dev_*_noisy.parquet"))]
    from benchmarks.calibration import generated_logs

    held_paths = [data_root() / "logs" / f"{n}_noisy.parquet" for n in SHIPPED]
    held_paths += sorted((args.demo / "eval_logs").glob("*_after*s.parquet")) + generated_logs()
    held = [read_log(f) for f in held_paths]
    dev_c = candidates(dev, stores)
    held_c = candidates(held, stores)

    grid = []
    for w, tau, ratio in itertools.product(*GRID.values()):
        s = ArbiterSettings(window_s=w, tau_s=tau, ratio=ratio)
        harmed, score = objective(pair_rows(dev_c, names, s))
        grid.append({"window_s": w, "tau_s": tau, "ratio": ratio, "harmed": harmed, "mean_log_ratio": score})
    grid = pd.DataFrame(grid).sort_values(["harmed", "mean_log_ratio"], kind="stable").reset_index(drop=True)
    best = grid.iloc[0]
    chosen = ArbiterSettings(window_s=float(best.window_s), tau_s=float(best.tau_s), ratio=float(best.ratio))
    shipped = ArbiterSettings()
    dev_t = pair_rows(dev_c, names, shipped)
    held_t = pair_rows(held_c, names, shipped)

    # the product path, every healed store at once, against the batch rule on the same candidates
    all_rows, agree = [], True
    for method in METHODS:
        arbiter = StoreArbiter("vy", method, settings=shipped).fit(stores["base"], [stores[n] for n in HEALED])
        for test in held:
            out = arbiter.predict(test.frame, vehicle_constants(test.vehicle))
            E, V, rate, truth = held_c[(test.name, method)]
            batch, _ = arbitrate(E, V, rate, shipped)
            agree &= bool(np.array_equal(batch, out["store"].to_numpy()))
            share = np.bincount(out["store"].to_numpy(), minlength=len(names)) / len(out)
            all_rows.append({"log": test.name, "method": method, "base": rmse(E[:, 0], truth),
                             "best healed": min(rmse(E[:, j], truth) for j in range(1, len(names))),
                             "worst healed": max(rmse(E[:, j], truth) for j in range(1, len(names))),
                             "arbitrated": rmse(out["estimate"].to_numpy(float), truth),
                             "base share": float(share[0]),
                             "stores used": ", ".join(f"{names[j]} {share[j]:.2f}" for j in range(1, len(names))
                                                      if share[j] > 0)})
    all_t = pd.DataFrame(all_rows)
    dens = density_rows(held, held_c, stores["base"], names)
    moved = (dens["healed, base on dense"] - dens["healed"]).abs()

    def md(t: pd.DataFrame) -> str:
        def cell(v) -> str:
            return f"{v:.4f}" if isinstance(v, float) else str(v)

        return "\n".join(["| " + " | ".join(map(str, t.columns)) + " |", "|" + "---|" * len(t.columns)]
                         + ["| " + " | ".join(cell(v) for v in row) + " |" for row in t.itertuples(index=False)])

    lines = ["# Healing that does no harm: the kinematic arbiter (`velheal.estimator.arbiter`, issue 11)", "",
             f"Made by `python -m benchmarks.heal_arbiter --demo {args.demo} --dev {args.dev}"
             f"{' --fused' if args.fused else ''}`. Stores: the demo's "
             f"base and healed stores ({', '.join(HEALED)}). Candidates' vy estimates with the default NW and GPR "
             "settings, each store alone; the arbiter outputs the base store's estimate unless a healed store's "
             "running kinematic residual is below `ratio` x the base store's (v_x from the wheel speeds; no truth "
             "read).", "",
             "## Settings, chosen on the development logs only", "",
             f"Development logs ({len(dev)}): {', '.join(t.name for t in dev)}. Objective: fewest (log, method, "
             "healed store) rows more than 10 % worse than base, then the mean log of arbitrated / the better of "
             "base and healed. Grid (best first):", "", md(grid.head(10)), "",
             f"Best on the development logs: window_s {chosen.window_s:g}, tau_s {chosen.tau_s:g}, ratio "
             f"{chosen.ratio:g}; shipped defaults: window_s {shipped.window_s:g}, tau_s {shipped.tau_s:g}, ratio "
             f"{shipped.ratio:g}" + (" (the same)." if chosen == shipped else
                                     " (differ: the defaults were not updated to this run's choice)."), "",
             "Development logs, shipped settings: " + summary(dev_t), "", md(per_store(dev_t)), "",
             md(dev_t.drop(columns=["best"])), "",
             "## Held out: the shipped logs, the demo's held-back step steer, the CommonRoad `ho_*` logs", "",
             "Shipped settings, base against each healed store alone: " + summary(held_t), "",
             md(per_store(held_t)), "", md(held_t.drop(columns=["best"])), "",
             "## Where the harm is: dense and thin parts of the base store (held-out logs)", "",
             "A sample is in a dense part when its 20th-nearest base row is nearer than the 90 % quantile of the "
             "base rows' own 20th-nearest distance (the admission's density space). Putting the base estimate "
             f"back on those samples moves a healed store's RMSE by at most {moved.max():.4f} m/s (median "
             f"{moved.median():.5f}); the largest |healed - base| there is "
             f"{dens['max |healed - base| dense'].max():.3f} m/s (median "
             f"{dens['max |healed - base| dense'].median():.4f}). The harm and the gain of healing are both where "
             "the base store is thin.", "",
             md(dens), "",
             *(fused_section(fused_rows({"development": dev, "held out": held}, stores), md) if args.fused else []),
             "## Every healed store at once (`StoreArbiter`, the product path), held-out logs", "",
             f"Its choices equal the batch rule's on every log: {agree}.", "", md(all_t), ""]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines[-8:]))
    return 0 if agree else 1


if __name__ == "__main__":
    raise SystemExit(main())
