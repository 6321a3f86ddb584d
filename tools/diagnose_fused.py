"""Per-step traces of the fused filter and of ``kf`` on a logged test with a truth (diagnosis only, not product).

Records per sample: the fused vy and vx, its kernel's vy and the sigma it is given, the bicycle correction's
innovation, its sigma and whether the gate refused it, k_c, the bias states, the vy variance; and the ``kf`` vy.
Prints per-second means (or a summary) against the truth.

    .venv/bin/python -m tools.diagnose_fused --store /work/stores/demo6/stores/base --t0 200 --t1 275 \
        --out /tmp/stan_trace.parquet --per-second
    .venv/bin/python -m tools.diagnose_fused --store /work/stores/demo6/stores/base \
        --report benchmarks/results/fused_stanford_diagnosis.md
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from velheal.estimator import ReferenceStore
from velheal.estimator.core import SAMPLE_COLUMNS
from velheal.estimator.fused import FusedEstimator, FusedNoise
from velheal.healing.constants import vehicle_constants
from velheal.models.logio import data_root, read_log
from velheal.models.observers import BicycleKalmanFilter

STANFORD = "stanford_20140222_01_01_03_250lm_first_half"


def trace(est: FusedEstimator, frame: pd.DataFrame, vehicle) -> pd.DataFrame:
    """Run the fused stream over ``frame`` recording its internals (same numbers as ``predict``)."""
    stream = est.stream(vehicle_constants(vehicle), axle_stiffness_n_per_rad=vehicle.axle_cornering_stiffness)
    f = stream.filter
    rec: dict = {}
    orig_bike, orig_vy = f.update_bicycle, f.update_vy

    def bike(delta, ay_m, r_m):
        x0 = f.x.copy()
        n, v = f.noise, f.vehicle
        vx, vy, br, kc = x0[0], x0[1], x0[4], x0[5]
        r = r_m - br
        if f.stiffness is not None and vx >= n.u_min_mps:
            c_f, c_r = kc * f.stiffness[0], kc * f.stiffness[1]
            a, b, m = v.cg_to_front_m, v.cg_to_rear_m, v.mass_kg
            pred = (c_f * (delta - (vy + a * r) / vx) + c_r * (b * r - vy) / vx) / m
            rec["bike_innov"] = ay_m - pred
            rec["bike_sigma"] = n.bicycle_ay_mps2 + n.bicycle_ay_growth * abs(ay_m)
        rej0 = f.rejected
        ok = orig_bike(delta, ay_m, r_m)
        rec["bike_refused"] = f.rejected > rej0
        rec["vy_after_bike"] = float(f.x[1])
        rec["dvy_bike"] = float(f.x[1] - x0[1])
        return ok

    def kvy(value, sigma):
        x0 = float(f.x[1])
        rec["kernel_sigma"] = sigma
        ok = orig_vy(value, sigma)
        rec["dvy_kernel"] = float(f.x[1]) - x0
        return ok

    f.update_bicycle, f.update_vy = bike, kvy
    rows = []
    cols = ["t", *SAMPLE_COLUMNS]
    for values in frame[cols].to_numpy(dtype=float):
        rec.clear()
        vy_before = float(f.x[1])
        res = stream.step(dict(zip(cols, values)))
        rows.append(dict(t=res.t, vx=res.vx, vy=res.vy, vy_lower=res.vy_lower, vy_upper=res.vy_upper,
                         kernel_vy=res.kernel_vy, kc=float(f.x[5]), b_ax=float(f.x[2]), b_ay=float(f.x[3]),
                         b_r=float(f.x[4]), sd_vy=math.sqrt(max(f.P[1, 1], 0)), sd_kc=math.sqrt(max(f.P[5, 5], 0)),
                         vy_pred=vy_before, **rec))
    out = pd.DataFrame(rows)
    out["kf_vy"] = BicycleKalmanFilter(vehicle).run(frame)
    for c in ("vx", "vy", "ay", "ax", "yaw_rate", "swa"):
        out[f"log_{c}"] = frame[c].to_numpy()
    return out


def rmse(a, b) -> float:
    return float(np.sqrt(np.nanmean((np.asarray(a) - np.asarray(b)) ** 2)))


def summary(tr: pd.DataFrame, label: str = "") -> str:
    truth = tr["log_vy"]
    beta = lambda vy, vx: np.degrees(np.arctan2(vy, vx))  # noqa: E731
    bt = beta(truth, tr["log_vx"])
    s = (f"{label} vy RMSE m/s (sideslip RMSE deg): fused {rmse(tr['vy'], truth):.3f} "
         f"({rmse(beta(tr['vy'], tr['vx']), bt):.2f}), its NW kernel {rmse(tr['kernel_vy'], truth):.3f} "
         f"({rmse(beta(tr['kernel_vy'], tr['log_vx']), bt):.2f}), kf {rmse(tr['kf_vy'], truth):.3f} "
         f"({rmse(beta(tr['kf_vy'], tr['log_vx']), bt):.2f}); fused 95 % coverage "
         f"{np.mean((truth >= tr['vy_lower']) & (truth <= tr['vy_upper'])):.2f}; bicycle corrections refused by "
         f"the gate {tr['bike_refused'].mean():.3f}")
    return s


BINS = (0.0, 1.0, 3.0, 6.0, 9.0, 15.0)  # |a_y| bands (m/s^2)
# attribution runs: one mechanism switched off or moved at a time (diagnosis only; none is a shipped setting)
VARIANTS = (
    ("shipped defaults", {}),
    ("b_ax, b_ay frozen at 0", dict(q_bias_a_mps2_rts=0.0, p0_bias_a_mps2=1e-4)),
    ("b_r frozen at 0", dict(q_bias_r_radps_rts=0.0, p0_bias_r_radps=1e-5)),
    ("k_c frozen at 1", dict(p0_stiffness=0.0, q_stiffness_rts=0.0)),
    ("kernel distance term 0", dict(kernel_distance_mps=0.0)),
    ("bicycle_ay_growth 0.1", dict(bicycle_ay_growth=0.1)),
    ("bicycle_ay_growth 0.4", dict(bicycle_ay_growth=0.4)),
    ("bicycle_ay_mps2 0.3", dict(bicycle_ay_mps2=0.3)),
)
WINDOWS = ((0.0, 200.0, "0-200 s (development)"), (200.0, 275.0, "200-275 s (the reported window)"))


def sideslip_rmse_deg(vy, vx, vy_true, vx_true) -> float:
    return rmse(np.degrees(np.arctan2(vy, vx)), np.degrees(np.arctan2(vy_true, vx_true)))


def band_table(tr: pd.DataFrame) -> list[str]:
    """Markdown rows per |a_y| band: RMSE of fused, kf, NW; the fused MSE share, mean error, kernel sigma,
    bicycle innovation RMS against its sigma, gate refusals."""
    e = tr["vy"] - tr["log_vy"]
    band = pd.cut(tr["log_ay"].abs(), BINS, right=False)
    lines = ["| abs(a_y) m/s^2 | samples | fused | kf | NW | fused MSE share | fused mean error | kernel sigma "
             "(median) | bicycle innovation RMS | bicycle sigma | gate refusals |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for b, g in tr.groupby(band, observed=True):
        eg = e[g.index]
        lines.append(f"| {b.left:g}-{b.right:g} | {len(g)} | {rmse(g['vy'], g['log_vy']):.3f} | "
                     f"{rmse(g['kf_vy'], g['log_vy']):.3f} | {rmse(g['kernel_vy'], g['log_vy']):.3f} | "
                     f"{float((eg ** 2).sum() / (e ** 2).sum()):.2f} | {float(eg.mean()):+.3f} | "
                     f"{float(g['kernel_sigma'].median()):.1f} | {float(np.sqrt(np.nanmean(g['bike_innov'] ** 2))):.2f} | "
                     f"{float(g['bike_sigma'].mean()):.2f} | {float(g['bike_refused'].mean()):.2f} |")
    return lines


def kinematic_residual(frame: pd.DataFrame) -> str:
    """How well the IMU kinematics hold on the INS truth: a_y,m - (dvy/dt + r vx), 1 s means, least squares
    on c + s a_y (the lateral accelerometer's slow offset and scale error the bias state would have to carry)."""
    sm = lambda x: pd.Series(x).rolling(40, center=True, min_periods=1).mean().to_numpy()  # noqa: E731
    kin = sm(np.gradient(frame["vy"].to_numpy(float), frame["t"].to_numpy(float))
             + frame["yaw_rate"].to_numpy(float) * frame["vx"].to_numpy(float))
    ay = sm(frame["ay"].to_numpy(float))
    res = ay - kin
    coef, *_ = np.linalg.lstsq(np.c_[np.ones(len(ay)), ay], res, rcond=None)
    hf = frame["ay"] - frame["ay"].rolling(9, center=True).mean()
    straight = frame["ay"].abs() < 1.0
    return (f"a_y,m - (dvy/dt + r vx) over 1 s on the INS truth, whole run: RMS {rmse(res, 0.0):.3f} m/s^2, "
            f"least squares {coef[0]:+.3f} + {coef[1]:+.4f} a_y m/s^2 (residual RMS "
            f"{rmse(res, np.c_[np.ones(len(ay)), ay] @ coef):.3f}); high-frequency a_y noise (minus its 9-sample "
            f"mean) on the straights (abs(a_y) < 1): {float(hf[straight].std()):.2f} m/s^2.")


def report(est: FusedEstimator, test, out: Path) -> None:
    f = test.frame
    segs = {w: f[(f["t"] >= w[0]) & (f["t"] <= w[1])].reset_index(drop=True) for w in WINDOWS}
    lines = ["# Fused-NW on the real Stanford run: where its vy error comes from (tools/diagnose_fused.py)", "",
             "Base reference store, shipped FusedNoise defaults unless named, the filter started afresh at each "
             "window's first sample (as `velheal estimate` on the cut log). Truth: the run's INS vy. "
             "Diagnosis only: no setting below is shipped or chosen on these numbers.", "",
             kinematic_residual(f), "",
             f"Base store vy range: {est.kernel_.y_range_[0]:.2f} to {est.kernel_.y_range_[1]:.2f} m/s "
             "(NW is a weighted mean of store rows: it cannot reach the run's 1-1.8 m/s in its 1 g turns).", ""]
    traces = {}
    for w, seg in segs.items():
        est.noise = FusedNoise()
        tr = trace(est, seg, test.vehicle)
        traces[w] = tr
        lines += [f"## {w[2]}, shipped defaults", "", summary(tr), "",
                  f"States: b_ay {tr['b_ay'].min():+.2f} to {tr['b_ay'].max():+.2f} m/s^2, b_r "
                  f"{tr['b_r'].min():+.3f} to {tr['b_r'].max():+.3f} rad/s, k_c {tr['kc'].min():.2f} to "
                  f"{tr['kc'].max():.2f}; sideslip RMSE fused "
                  f"{sideslip_rmse_deg(tr['vy'], tr['vx'], tr['log_vy'], tr['log_vx']):.2f} deg, kf "
                  f"{sideslip_rmse_deg(tr['kf_vy'], tr['log_vx'], tr['log_vy'], tr['log_vx']):.2f} deg.", "",
                  *band_table(tr), ""]
    lines += ["## One mechanism at a time", "",
              "| variant | " + " | ".join(f"{w[2]} vy RMSE (sideslip deg) | b_ay range" for w in WINDOWS) + " |",
              "|---|" + "---|---|" * len(WINDOWS)]
    for name, kw in VARIANTS:
        cells = []
        for w, seg in segs.items():
            est.noise = replace(FusedNoise(), **kw)
            tr = trace(est, seg, test.vehicle) if kw else traces[w]
            cells += [f"{rmse(tr['vy'], tr['log_vy']):.3f} "
                      f"({sideslip_rmse_deg(tr['vy'], tr['vx'], tr['log_vy'], tr['log_vx']):.2f})",
                      f"{tr['b_ay'].min():+.2f} to {tr['b_ay'].max():+.2f}"]
            print(name, w[2], cells[-2], flush=True)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    est.noise = FusedNoise()
    out.write_text("\n".join(lines) + "\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--store", required=True)
    p.add_argument("--t0", type=float, default=200.0)
    p.add_argument("--t1", type=float, default=275.0)
    p.add_argument("--out", help="Parquet file of the per-sample trace")
    p.add_argument("--per-second", action="store_true")
    p.add_argument("--report", help="markdown file: both windows by a_y band and the attribution runs")
    p.add_argument("--set", nargs="*", default=[], help="FusedNoise overrides name=value")
    a = p.parse_args(argv)
    test = read_log(data_root() / "real" / f"{STANFORD}.parquet", require=("vx", "vy"))
    kw = {}
    for s in a.set:
        k, v = s.split("=")
        kw[k] = v == "true" if v in ("true", "false") else type(getattr(FusedNoise(), k))(float(v))
    est = FusedEstimator("nw", noise=replace(FusedNoise(), **kw)).fit(ReferenceStore.load(Path(a.store)))
    if a.report:
        report(est, test, Path(a.report))
        return
    f = test.frame
    seg = f[(f["t"] >= a.t0) & (f["t"] <= a.t1)].reset_index(drop=True)
    tr = trace(est, seg, test.vehicle)
    if a.out:
        tr.to_parquet(a.out)
    print(summary(tr, f"{a.t0:g}-{a.t1:g} s"))
    if a.per_second:
        cols = ["log_vx", "log_ay", "log_vy", "vy", "kernel_vy", "kernel_sigma", "kf_vy", "kc", "b_ay", "b_r",
                "bike_innov", "bike_sigma", "bike_refused"]
        print(tr.assign(sec=np.floor(tr["t"])).groupby("sec")[cols].mean().round(3).to_string())


if __name__ == "__main__":
    main()
