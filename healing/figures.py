"""Figures of the healing package (matplotlib Agg, atomic PNG writes by :func:`velheal.plotting.save_figure`).

* ``reduction_figure``: original vs reduced points, vy (kph) against road-wheel angle (deg), with the dense
  region |vy| < 1 kph, |angle| < 1 deg zoomed on the right (thesis fig. 3.1);
* ``phase_plane_figure``: flick trajectories of one (vx, mu) in the beta–r plane with the Bobier–Gerdes envelope
  (red), the front-slip lines (black, eq. 6.3), and the delta = 0 nullclines of the Fiala bicycle model (thesis
  fig. 6.22/6.24);
* ``acceleration_in_turn_figure``: acceleration-in-turn runs per friction, one colour per steering level,
  beta–r plane and sideslip against speed (thesis fig. 6.26);
* ``regen_overlay``: a logged test against its regenerations (thesis fig. 6.10).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from velheal.models.envelope import boundary, envelope, lines
from velheal.models.vehicle import Vehicle
from velheal.plotting import plt, save_figure

DEG = 180.0 / math.pi
KPH_PER_MPS = 3.6


def reduction_figure(original: pd.DataFrame, reduced: pd.DataFrame, path: str | Path, vy: str = "vy",
                     angle: str = "delta", title: str = "") -> Path:
    """Fig. 3.1: red circles the original points, blue dots the reduced ones; right: the dense-region zoom."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    xo, yo = original[angle].to_numpy() * DEG, original[vy].to_numpy() * KPH_PER_MPS
    xr, yr = reduced[angle].to_numpy() * DEG, reduced[vy].to_numpy() * KPH_PER_MPS
    zo = (np.abs(xo) < 1.0) & (np.abs(yo) < 1.0)
    zr = (np.abs(xr) < 1.0) & (np.abs(yr) < 1.0)
    for ax, sel_o, sel_r, lim in ((axes[0], slice(None), slice(None), None), (axes[1], zo, zr, 1.0)):
        # markers of a line, not a scatter: Agg rasterises the marker once and stamps it per point (the scatter
        # of 200 000 circles was 7 s of the demo's first step); ms is the diameter of scatter's area s
        ax.plot(xo[sel_o], yo[sel_o], ls="none", marker="o", ms=math.sqrt(18), mfc="none", mec="tab:red",
                mew=0.5, label=f"original ({np.count_nonzero(np.ones_like(xo)[sel_o]):,} points)")
        ax.plot(xr[sel_r], yr[sel_r], ls="none", marker="o", ms=math.sqrt(2), mew=0, color="tab:blue",
                label=f"reduced ({np.count_nonzero(np.ones_like(xr)[sel_r]):,} points)")
        ax.set_xlabel("road-wheel angle (deg)")
        ax.set_ylabel("vy (kph)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        if lim:
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_title("dense region |vy| < 1 kph, |angle| < 1 deg")
        else:
            ax.set_title(title or "reduction")
    fig.tight_layout()
    return save_figure(fig, Path(path))


def _envelope_overlay(ax, vehicle: Vehicle, vx_mps: float, mu: float, nullclines: bool) -> None:
    env = envelope(vehicle, vx_mps, mu)
    b, r = boundary(env)
    ax.plot(b * DEG, r * DEG, color="red", lw=2, label="envelope (eq. 6.1, 6.2)")
    ls = lines(env)
    for key in ("front_max", "front_min"):
        bb, rr = ls[key]
        ax.plot(bb * DEG, rr * DEG, color="black", lw=1, ls="--", label="front slip (eq. 6.3)" if key == "front_max" else None)
    if nullclines:
        from velheal.models.steady_state import nullclines as ncl

        ext = 1.6 * env.r_max
        r_grid = np.linspace(-ext, ext, 121)
        beta_grid = np.linspace(-3 * env.tan_alpha_sl_r, 3 * env.tan_alpha_sl_r, 121)
        n = ncl(vehicle, vx_mps, mu, 0.0, beta_grid, r_grid)
        ax.plot(n.beta_vdot0 * DEG, r_grid * DEG, color="tab:green", lw=1, label="v̇ = 0 (δ = 0)")
        ax.plot(beta_grid * DEG, n.r_rdot0 * DEG, color="tab:purple", lw=1, label="ṙ = 0 (δ = 0)")


def _read(out_dir: Path, run_id: str) -> pd.DataFrame:
    return pd.read_parquet(out_dir / f"{run_id}.parquet", columns=["t", "vx", "beta", "yaw_rate", "swa"])


def phase_plane_figure(out_dir: str | Path, runs: pd.DataFrame, vehicle: Vehicle, speed_kph: float, mu: float,
                       path: str | Path, nullclines: bool = True) -> Path:
    """Fig. 6.24: the flicks of one (speed, mu) in the beta–r plane, one colour per steering level."""
    out_dir = Path(out_dir)
    sel = runs[(runs["maneuver"] == "flick") & np.isclose(runs["speed_kph"], speed_kph) & np.isclose(runs["mu"], mu)
               & (runs["status"] != "failed")].sort_values("level")
    fig, ax = plt.subplots(figsize=(8, 6.5))
    cmap = plt.get_cmap("viridis", max(2, len(sel)))
    for i, (_, row) in enumerate(sel.iterrows()):
        f = _read(out_dir, row["id"])
        ax.plot(f["beta"] * DEG, f["yaw_rate"] * DEG, color=cmap(i), lw=1.2,
                label=f"swa {row['swa_deg']:.0f}° ({row['limit_ratio']:.2f}× limit), {row['stop_reason']}")
    _envelope_overlay(ax, vehicle, speed_kph / KPH_PER_MPS, mu, nullclines)
    env = envelope(vehicle, speed_kph / KPH_PER_MPS, mu)
    ax.set_xlim(-4 * env.tan_alpha_sl_r * DEG, 4 * env.tan_alpha_sl_r * DEG)
    ax.set_ylim(-1.8 * env.r_max * DEG, 1.8 * env.r_max * DEG)
    ax.set_xlabel("sideslip β (deg)")
    ax.set_ylabel("yaw rate r (deg/s)")
    ax.set_title(f"{vehicle.name}: flicks at {speed_kph:.0f} kph, μ = {mu:g}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return save_figure(fig, Path(path))


def acceleration_in_turn_figure(out_dir: str | Path, runs: pd.DataFrame, vehicle: Vehicle, path: str | Path,
                                mus: Sequence[float] = (0.6, 0.8), slope_mps2: float | None = None) -> Path:
    """Fig. 6.26: acceleration-in-turn runs at each mu (columns), one colour per steering level; top: beta–r
    plane, bottom: sideslip against vx. ``slope_mps2`` picks one ramp slope (default: the middle one)."""
    out_dir = Path(out_dir)
    ait = runs[(runs["maneuver"] == "acceleration in turn") & (runs["status"] != "failed")]
    slopes = np.sort(ait["slope_mps2"].unique())
    if slope_mps2 is None and len(slopes):
        slope_mps2 = float(slopes[len(slopes) // 2])
    fig, axes = plt.subplots(2, len(mus), figsize=(6 * len(mus), 9), squeeze=False)
    for j, mu in enumerate(mus):
        sel = ait[np.isclose(ait["mu"], mu) & np.isclose(ait["slope_mps2"], slope_mps2)].sort_values("level")
        cmap = plt.get_cmap("plasma", max(2, len(sel) + 1))
        for i, (_, row) in enumerate(sel.iterrows()):
            f = _read(out_dir, row["id"])
            label = f"swa {row['swa_deg']:.0f}° (limit at {row['speed_kph']:.0f} kph), {row['stop_reason']}"
            axes[0, j].plot(f["beta"] * DEG, f["yaw_rate"] * DEG, color=cmap(i), lw=1.2, label=label)
            axes[1, j].plot(f["vx"] * KPH_PER_MPS, f["beta"] * DEG, color=cmap(i), lw=1.2)
        axes[0, j].set_xlabel("sideslip β (deg)")
        axes[0, j].set_ylabel("yaw rate r (deg/s)")
        axes[0, j].set_title(f"acceleration in turn, μ = {mu:g}, {slope_mps2:g} m/s²")
        axes[0, j].legend(fontsize=6, loc="best")
        axes[1, j].set_xlabel("vx (kph)")
        axes[1, j].set_ylabel("sideslip β (deg)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    fig.suptitle(vehicle.name)
    fig.tight_layout()
    return save_figure(fig, Path(path))


def regen_overlay(original: pd.DataFrame, regenerated: Mapping[str, pd.DataFrame], path: Path,
                  title: str = "") -> Path:
    """Original vs regenerated vx, vy, swa, ay, r (like the thesis's Figure 6.10)."""
    rows = [("vx", "vx (m/s)", 1.0), ("vy", "vy (m/s)", 1.0), ("swa", "swa (deg)", 180 / np.pi),
            ("ay", "ay (m/s²)", 1.0), ("yaw_rate", "r (deg/s)", 180 / np.pi)]
    fig, axes = plt.subplots(len(rows), 1, figsize=(9, 11), sharex=True)
    for ax, (col, label, k) in zip(axes, rows):
        if col in original:
            ax.plot(original["t"], original[col] * k, "k", lw=1.4, label="original")
        for name, f in regenerated.items():
            if col in f:
                ax.plot(f["t"], f[col] * k, lw=0.9, label=name)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=3)
    axes[-1].set_xlabel("t (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


__all__ = ["acceleration_in_turn_figure", "phase_plane_figure", "reduction_figure", "regen_overlay"]
