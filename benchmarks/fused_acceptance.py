"""Issue 12 acceptance figures of ``--method fused`` on the shipped logs (clean and noisy), held-out CommonRoad
logs and the real Stanford run.

vy: RMSE of kf, nw, gpr and fused (nw and gpr inside) on every store (base, healed_regen, healed_manifold), the
fused 95 % coverage and vx RMSE; every acceptance bullet checked per row. Held-out logs: the development logs
(``tools.dev_logs``) and the held-out calibration logs (``benchmarks/calibration.py``), noisy, generated here
when absent. Stanford 200-275 s with stores that never saw those seconds (base; healed from the first 200 s,
the README's loop) and a figure. The fused noise settings were fitted on simulator data
(``tools/fit_fused_noise.py``), never on any of these logs.

    .venv/bin/python -m benchmarks.fused_acceptance --stores /work/stores/demo/stores \
        --stanford-stores /work/stores/stan /work/stores/stan2 --held-out /work/stores/fused_held_out \
        --out benchmarks/results/fused_acceptance.md
"""

from __future__ import annotations

import argparse
import copy
import math
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from velheal.estimator import ReferenceStore
from velheal.estimator.figures import methods_overlay
from velheal.estimator.fused import FusedNoise
from velheal.models.logio import data_root, read_log
from velheal.pipelines.estimate import fitted_estimator, metrics_of, run_estimation

LATERAL = ("lat1_dlc_85kph_dry", "lat2_step_steer_70kph", "lat3_low_speed_step_steer_wet",
           "lat4_harsh_steer_ice_lt20kph", "lat5_low_speed_harsh_steer_wet", "lat6_flick_80kph")
LONGITUDINAL = ("lon1_wide_speed_range", "lon2_dlc_mu06", "lon3_accel_brake_steer_mu06")
# the healed store each harsh log is judged with (the issue: "at least 20 % below ... with the healed store")
HARSH = {"lat3_low_speed_step_steer_wet": "healed_regen", "lat4_harsh_steer_ice_lt20kph": "healed_regen",
         "lat5_low_speed_harsh_steer_wet": "healed_regen", "lat6_flick_80kph": "healed_manifold",
         "dev_lowspeed_harsh_escort_mu03": "healed_manifold", "dev_flick_70kph_bmw_mu06": "healed_manifold"}
STORES = ("base", "healed_regen", "healed_manifold")
STANFORD = "stanford_20140222_01_01_03_250lm_first_half"
STANFORD_STORES = ("healed_regen", "healed_both")
METHODS = ("nw", "gpr", "fused-nw", "fused-gpr")
COVER_BAND = (0.90, 0.97)


def _rmse(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, float) - np.asarray(b, float)) ** 2)))


def held_out_logs(folder: Path) -> list[Path]:
    """The noisy development and held-out calibration logs (CommonRoad multi-body model), generated if absent."""
    from benchmarks.calibration import held_out_maneuvers
    from tools.commonroad_logs import write_maneuver
    from tools.dev_logs import maneuvers
    from velheal.models.sensors import SensorNoise

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for m in [*maneuvers(), *held_out_maneuvers()]:
        path = folder / f"{m.name}_noisy.parquet"
        if not path.exists():
            write_maneuver(m, folder, SensorNoise())
        out.append(path)
    return out


def _previous(est):
    """The fused estimator ``est`` with the vy interval settings before the coverage fit (estimates unchanged)."""
    from tools.fit_fused_noise import PREVIOUS_INTERVAL

    old = copy.copy(est)
    old.noise = replace(est.noise, **PREVIOUS_INTERVAL)
    return old


def _row(test, stores: dict, est: dict, previous: bool = False) -> dict:
    """vy RMSE of every method on every store, fused coverage (and valid points) and vx RMSE; ``previous``: also
    the coverage with the interval settings before the coverage fit."""
    row = {"kf": metrics_of(test, run_estimation(test, "vy", "kf"))["rmse"]}
    for s in stores:
        for m in METHODS:
            method = "fused" if m.startswith("fused") else m
            res = run_estimation(test, "vy", method, est[(m, s)])
            mm = metrics_of(test, res)
            row[(m, s)] = mm["rmse"]
            if method == "fused":
                row[("cov", m, s)] = mm["coverage"]
                row[("n", m, s)] = mm["n_points"]
                row[("vx", m, s)] = _rmse(res.frame["vx_est"], test.frame["vx"])
                if previous:
                    row[("cov_prev", m, s)] = metrics_of(test, run_estimation(test, "vy", method, _previous(
                        est[(m, s)])))["coverage"]
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stores", required=True, help="folder with base/, healed_regen/, healed_manifold/")
    p.add_argument("--stanford-stores", required=True, nargs="+",
                   help="folder(s) with healed_regen/ and healed_both/ made from Stanford's first 200 s only")
    p.add_argument("--held-out", required=True, help="folder of the held-out CommonRoad logs (made if absent)")
    p.add_argument("--out", required=True)
    p.add_argument("--figures", default="benchmarks/results/figures")
    args = p.parse_args()
    warnings.simplefilter("ignore")
    root = Path(args.stores)
    stores = {n: ReferenceStore.load(root / n) for n in STORES}
    est = {}
    for s, store in stores.items():
        for m in ("nw", "gpr"):
            est[(m, s)] = fitted_estimator(store, "vy", m)
            est[(f"fused-{m}", s)] = fitted_estimator(store, "vy", "fused", kernel=m)
    logs = data_root() / "logs"
    shipped = [(f"{b}{sfx}", logs / f"{b}{sfx}.parquet") for b in LATERAL + LONGITUDINAL for sfx in ("", "_noisy")]
    held = [(p_.name.removesuffix(".parquet"), p_) for p_ in held_out_logs(Path(args.held_out))]
    rows = {}
    for name, path in shipped + held:
        rows[name] = _row(read_log(path), stores, est, previous=name.endswith("_noisy") and path.parent == logs)
        print(name, {k: round(v, 4) for k, v in rows[name].items() if isinstance(k, str) or len(k) == 2},
              flush=True)

    met = {"mild": [], "harsh": [], "cover": []}
    lines = ["# `--method fused`: acceptance figures (issue 12)", "",
             f"Noise settings (fitted on simulator data only, `tools/fit_fused_noise.py`, "
             f"`benchmarks/results/fused_noise_fit.md`): `{FusedNoise().describe()}`", "",
             "Stores: the demo's (`velheal demo`): base, healed_regen (tests 3 and 4 regenerated), healed_manifold "
             "(the Equinox harsh sweep). Held-out logs: the development logs (`tools.dev_logs`) and the held-out "
             "calibration logs (`benchmarks/calibration.py`), CommonRoad multi-body, noisy; no setting was fitted "
             "on any log of this page.", "",
             "## vy RMSE (m/s) per log x store", "",
             "`best` = the best of kf, nw and gpr on that store; `/best` = fused-nw / fused-gpr over it. Bullet 1: "
             "<= 1.05 on every row; harsh logs (marked H) with their healed store: <= 0.80.", "",
             "| log | store | kf | nw | gpr | fused-nw | fused-gpr | best | /best nw / gpr | coverage nw / gpr "
             "| fused-nw vx |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, row in rows.items():
        base_name = name.removesuffix("_noisy")
        for s in stores:
            best = min(row["kf"], row[("nw", s)], row[("gpr", s)])
            rn, rg = row[("fused-nw", s)] / best, row[("fused-gpr", s)] / best
            harsh = HARSH.get(base_name) == s
            limit = 0.80 if harsh else 1.05
            (met["harsh"] if harsh else met["mild"]).append((name, s, rn <= limit, rg <= limit))
            if ("cov_prev", "fused-nw", s) in row:
                met["cover"].append((name, s, row[("cov", "fused-nw", s)], row[("cov", "fused-gpr", s)],
                                     row[("cov_prev", "fused-nw", s)], row[("cov_prev", "fused-gpr", s)],
                                     row[("n", "fused-nw", s)], row[("n", "fused-gpr", s)]))
            mark = lambda r: f"**{r:.2f}**" if r <= limit else f"{r:.2f}"  # noqa: E731
            lines.append(
                f"| {name}{' (H)' if harsh else ''} | {s} | {row['kf']:.4f} | {row[('nw', s)]:.4f} | "
                f"{row[('gpr', s)]:.4f} | {row[('fused-nw', s)]:.4f} | {row[('fused-gpr', s)]:.4f} | {best:.4f} | "
                f"{mark(rn)} / {mark(rg)} | {row[('cov', 'fused-nw', s)]:.2f} / {row[('cov', 'fused-gpr', s)]:.2f} "
                f"| {row[('vx', 'fused-nw', s)]:.4f} |")

    def tally(items, i):
        return f"{sum(x[i] for x in items)} of {len(items)}"

    lines += ["", "Bold: the bullet holds on that row.", "",
              "## vx RMSE (m/s) on the longitudinal logs, base store (target 0.083 m/s = 0.3 kph)", "",
              "| log | wheel-speed kf | nw | fused-nw | fused-gpr |", "|---|---|---|---|---|"]
    vx_ok = []
    for b in LONGITUDINAL:
        for sfx in ("", "_noisy"):
            test = read_log(logs / f"{b}{sfx}.parquet")
            kf = metrics_of(test, run_estimation(test, "vx", "kf"))["rmse"]
            nw = metrics_of(test, run_estimation(test, "vx", "nw", fitted_estimator(stores["base"], "vx", "nw")))
            fn, fg = rows[f"{b}{sfx}"][("vx", "fused-nw", "base")], rows[f"{b}{sfx}"][("vx", "fused-gpr", "base")]
            vx_ok.append(max(fn, fg) <= 0.083)
            lines.append(f"| {b}{sfx} | {kf:.4f} | {nw['rmse']:.4f} | {fn:.4f} | {fg:.4f} |")

    test = read_log(data_root() / "real" / f"{STANFORD}.parquet", require=("vx", "vy"))
    f = test.frame
    seg = replace(test, frame=f[(f["t"] >= 200.0) & (f["t"] <= 275.0)].reset_index(drop=True))
    stan = {"base": stores["base"], **{f"{Path(d).name}/{n}": ReferenceStore.load(Path(d) / n)
                                       for d in args.stanford_stores for n in STANFORD_STORES}}
    lines += ["", "## Stanford run, 200-275 s, stores that never saw those seconds; target 0.3 m/s, goal 0.15", "",
              "base: the demo's base store; `<folder>/healed_regen`, `<folder>/healed_both`: base healed with the "
              "regeneration of the first 200 s (and the calibrated car's sweep), the README's Stanford loop "
              f"({', '.join(Path(d).name for d in args.stanford_stores)}: one folder per run of that loop).", "",
              "| method | store | vy RMSE (m/s) | sideslip RMSE (deg) | coverage |", "|---|---|---|---|---|"]
    vx_true = seg.frame["vx"].to_numpy(float)
    beta_true = np.degrees(np.arctan2(seg.frame["vy"].to_numpy(float), vx_true))
    curves, stan_best = [], {}
    for s, store in stan.items():
        for m in ("kf", *METHODS):
            if m == "kf" and s != "base":
                continue
            method = "fused" if m.startswith("fused") else m
            e = None if m == "kf" else (est[(m, s)] if s == "base" else
                                        fitted_estimator(store, "vy", method, kernel=m.removeprefix("fused-")))
            res = run_estimation(seg, "vy", method, e)
            mm = metrics_of(seg, res)
            vx_est = res.frame["vx_est"].to_numpy(float) if method == "fused" else vx_true
            beta = np.degrees(np.arctan2(res.frame["estimate"].to_numpy(float), vx_est))
            cover = "" if math.isnan(mm["coverage"]) else f"{mm['coverage']:.2f}"
            lines.append(f"| {m} | {s} | {mm['rmse']:.4f} | {_rmse(beta, beta_true):.3f} | {cover} |")
            print(lines[-1], flush=True)
            if method == "fused":
                stan_best[(m, s)] = mm["rmse"]
            if m in ("kf", "fused-nw", "nw"):
                curves.append((f"{m} / {s}", res.frame))
    lines.append(f"\nThe segment's own sideslip RMS: {float(np.sqrt(np.mean(beta_true ** 2))):.2f} deg.")
    fig = methods_overlay(seg, curves, "vy", Path(args.figures) / "fused_stanford_200_275.png",
                          title="Stanford 200-275 s (stores that never saw it)")
    lines.append(f"\n![Stanford 200-275 s]({Path(fig).relative_to(Path(args.out).parent)})")

    cov = met["cover"]
    band = lambda c: COVER_BAND[0] <= c <= COVER_BAND[1]  # noqa: E731
    lines += ["", "## vy 95 % coverage on the noisy shipped logs (valid samples)", "",
              "Previous: the interval before the coverage fit (interval_scale 1, interval_disagreement 1, z 1.96); "
              "now: the shipped settings (`interval_*`, fitted on the fit items of `tools/fit_fused_noise.py` "
              "only, their leave-one-log-out coverage in `benchmarks/results/fused_noise_fit.md`). The estimates "
              "are the same.", "",
              "| log | store | fused-nw previous | fused-nw | fused-gpr previous | fused-gpr |",
              "|---|---|---|---|---|---|",
              *[f"| {n} | {s} | {pn:.3f} | {cn:.3f} | {pg:.3f} | {cg:.3f} |"
                for n, s, cn, cg, pn, pg, _nn, _ng in cov]]

    def pooled(i, w):
        return float(np.average([c[i] for c in cov], weights=[c[w] for c in cov]))

    def summary(i, w):
        vals = [c[i] for c in cov]
        return (f"{sum(map(band, vals))} of {len(vals)} rows in {COVER_BAND[0]:.2f}-{COVER_BAND[1]:.2f}, median "
                f"{np.median(vals):.3f}, range {min(vals):.3f}-{max(vals):.3f}, pooled over all valid samples "
                f"{pooled(i, w):.3f}")

    lines += ["", f"- fused-nw now: {summary(2, 6)}; previous: {summary(4, 6)}.",
              f"- fused-gpr now: {summary(3, 7)}; previous: {summary(5, 7)}."]
    fit_md = Path(__file__).parent / "results" / "fused_noise_fit.md"
    fit_line = next((ln for ln in fit_md.read_text(encoding="utf-8").splitlines()
                     if ln.startswith("vy 95 % coverage per fit item")), None) if fit_md.exists() else None
    if fit_line:
        lines.append(f"- On the fit data (`{fit_md.name}`, per fit item there): {fit_line[0].lower()}{fit_line[1:]}")
    lines += ["", "## Acceptance (issue 12 item 4)", "",
              f"- vy within 5 % of the best single method: fused-nw {tally(met['mild'], 2)}, fused-gpr "
              f"{tally(met['mild'], 3)} rows (non-harsh rows of every log x store).",
              f"- vy at least 20 % below the best on the harsh logs with their healed store: fused-nw "
              f"{tally(met['harsh'], 2)}, fused-gpr {tally(met['harsh'], 3)}.",
              f"- 95 % coverage in 0.90-0.97 on the noisy shipped logs: fused-nw "
              f"{sum(band(c[2]) for c in cov)} of {len(cov)}, fused-gpr {sum(band(c[3]) for c in cov)} of "
              f"{len(cov)} log x store rows (median {np.median([c[2] for c in cov]):.2f} / "
              f"{np.median([c[3] for c in cov]):.2f}; pooled {pooled(2, 6):.3f} / {pooled(3, 7):.3f}).",
              f"- vx within 0.083 m/s on the longitudinal logs: {sum(vx_ok)} of {len(vx_ok)}.",
              f"- Stanford 200-275 s <= 0.3 m/s: best fused {min(stan_best.values()):.3f} m/s "
              f"({min(stan_best, key=stan_best.get)}).",
              "- cost: `benchmarks/bench_fused.py`."]
    Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(args.out)


if __name__ == "__main__":
    main()
