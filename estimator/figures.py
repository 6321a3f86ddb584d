"""Figures of the estimator's data (matplotlib Agg, atomic PNG writes by :func:`velheal.plotting.save_figure`).

* ``estimation_panels``: counts in the ellipsoid and used, truth vs estimate with the GPR band, error (thesis
  figs. 5.2, 6.2, 6.5);
* ``worst_point_distribution``: the reference points selected for the worst estimate (figs. 6.3, 6.4);
* ``plot_importances``: per-feature importances (figs. 4.1, 4.4).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.ticker import FixedFormatter, FixedLocator

from velheal.plotting import plt, save_figure

from .features import VehicleConstants

if TYPE_CHECKING:  # annotations only: pandas is not needed to draw
    import pandas as pd


def _margins(fig, *, title: bool, hspace: float, left_in: float = 0.85, right_in: float = 0.2,
             bottom_in: float = 0.55) -> None:
    """Fixed margins in inches (room for the tick labels, axis labels and the title) instead of
    ``tight_layout``, which measured every artist and cost 0.35 of a panel figure's 0.55 s: the demo draws
    hundreds of these figures."""
    w, h = fig.get_size_inches()
    top_in = 0.55 if title else 0.2
    fig.subplots_adjust(left=left_in / w, right=1 - right_in / w, bottom=bottom_in / h, top=1 - top_in / h,
                        hspace=hspace)


def methods_overlay(test, curves: list[tuple[str, pd.DataFrame]], target: str, path: Path, title: str = "") -> Path:
    """One log, every method x reference: truth and each estimate over time, the fused 95 % intervals shaded,
    and the sideslip (deg, from each estimate and the logged vx) below for vy."""
    f = test.frame
    t = f["t"].to_numpy(float)
    truth = f[target].to_numpy(float) if target in f else None
    panels = 2 if target == "vy" and "vx" in f else 1
    fig, axes = plt.subplots(panels, 1, figsize=(10, 4 + 2.5 * (panels - 1)), sharex=True, squeeze=False)
    ax = axes[0, 0]
    for label, frame in curves:
        if label.startswith("fused"):
            ax.fill_between(frame["t"], frame["lower"], frame["upper"], alpha=0.18, lw=0, label=f"{label} 95 %")
    if truth is not None:
        ax.plot(t, truth, "k", lw=1.6, label="ground truth")
    for label, frame in curves:
        ax.plot(frame["t"], frame["estimate"], lw=1.3 if label.startswith("fused") else 0.8, label=label)
    values = np.concatenate([fr["estimate"].to_numpy(float) for _, fr in curves]
                            + ([truth] if truth is not None else []))
    values = values[np.isfinite(values)]
    if values.size:
        a, b = np.percentile(values, [0.5, 99.5])
        pad = 0.25 * max(b - a, 0.1)
        ax.set_ylim(a - pad, b + pad)
    ax.set_ylabel(f"{target} (m/s)")
    ax.legend(fontsize=7, loc="upper right", ncol=2)
    if panels == 2:
        vx = f["vx"].to_numpy(float)
        bx = axes[1, 0]
        if truth is not None:
            bx.plot(t, np.degrees(np.arctan2(truth, vx)), "k", lw=1.6, label="ground truth")
        for label, frame in curves:
            bx.plot(frame["t"], np.degrees(np.arctan2(frame["estimate"].to_numpy(float), vx)), lw=0.8, label=label)
        bx.set_ylabel("sideslip (deg)")
    for a_ in axes[:, 0]:
        a_.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    if title:
        fig.suptitle(title)
    _margins(fig, title=bool(title), hspace=0.08)
    return save_figure(fig, path)


_CANVAS = threading.local()  # per thread (matplotlib is not thread-safe): the figures drawn again, by kind


def _canvas(key: tuple, make):
    """This thread's figure ``key`` (``make()`` -> (fig, axes) the first time), emptied of the last drawing's
    curves, patches, texts, legends, limits and colour cycle.

    Drawing every estimate of a kind into one figure keeps its axes and their ticks, whose making cost half of
    each figure (panels 0.19 -> 0.12 CPU s measured; a comparison draws one per log, method and store); the
    pixels are those of a new figure (tested)."""
    kept = getattr(_CANVAS, "figures", None)
    if kept is None:
        kept = _CANVAS.figures = {}
    if key not in kept:
        kept[key] = make()
        return kept[key]
    fig, axes = kept[key]
    for ax in axes:
        for artist in [*ax.lines, *ax.collections, *ax.patches, *ax.texts]:
            artist.remove()
        if ax.get_legend() is not None:
            ax.get_legend().remove()
        ax.set_title("")
        ax.relim()  # no artist left: the data limits start empty, as a new axes' do
        ax.set_autoscale_on(True)
        ax.set_prop_cycle(None)  # the colours start again from the first
    if fig._suptitle is not None:
        fig._suptitle.remove()
        fig._suptitle = None
    return fig, axes


def _panels_figure():
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True, gridspec_kw={"height_ratios": [1, 2, 1]})
    axes[0].set_yscale("symlog", linthresh=10)
    return fig, list(axes)


def estimation_panels(test, estimation, path: Path, title: str = "") -> Path:
    """The thesis's three panels (Figures 5.2, 6.2, 6.5): counts in the ellipsoid and used; truth vs estimate
    (with the GPR 95 % band); error."""
    f = estimation.frame
    t = f["t"].to_numpy(float)
    truth = test.frame[estimation.target].to_numpy(float) if estimation.target in test.frame else None
    fig, axes = _canvas(("panels",), _panels_figure)
    axes[0].plot(t, f["n_ellipsoid"], lw=0.8, label="in ellipsoid")
    axes[0].plot(t, f["n_used"], lw=0.8, label="used")
    axes[0].set_ylabel("reference points")
    axes[0].legend(fontsize=8, loc="upper right")
    lo, hi = f["lower"].to_numpy(float), f["upper"].to_numpy(float)
    if np.isfinite(lo).any():
        axes[1].fill_between(t, lo, hi, color="tab:orange", alpha=0.25, lw=0, label="95 % interval")
    if truth is not None:
        axes[1].plot(t, truth, "k", lw=1.2, label="ground truth")
    axes[1].plot(t, f["estimate"], color="tab:orange", lw=1.0, label="estimate")
    axes[1].set_ylabel(f"{estimation.target} (m/s)")
    axes[1].legend(fontsize=8, loc="upper right")
    lines = np.concatenate([f["estimate"].to_numpy(float), [] if truth is None else np.asarray(truth, float)])
    lines = lines[np.isfinite(lines)]
    if lines.size:  # the band may be far wider than the signals (no reference near): keep the signals readable
        a, b = float(lines.min()), float(lines.max())
        pad = 0.5 * max(b - a, 0.1)
        axes[1].set_ylim(a - pad, b + pad)
    if truth is not None:
        axes[2].plot(t, f["estimate"].to_numpy(float) - truth, color="tab:red", lw=0.8)
    axes[2].set_ylabel("error (m/s)")
    axes[2].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    _margins(fig, title=bool(title), hspace=0.1)
    return save_figure(fig, path, close=False)


def worst_point_distribution(test, estimation, estimator, store, vehicle: VehicleConstants,
                             path: Path) -> Path | None:
    """Box plots and histograms of the normalised features of the reference points selected for the estimate
    with the largest error (Figures 6.3 and 6.4); the test point is marked in red. ``test``: a logged test
    (``.frame`` with the target), ``estimation``: its estimate (``.frame``, ``.target``; ``.features``, the
    query features by row, where the estimate kept them), ``vehicle``: the constants the estimate was run
    with."""
    if estimation.target not in test.frame:
        return None
    err = np.abs(estimation.frame["estimate"].to_numpy(float) - test.frame[estimation.target].to_numpy(float))
    err[~estimation.frame["valid"].to_numpy(bool)] = np.nan
    if not np.isfinite(err).any():
        return None
    k = int(np.nanargmax(err))
    frame = test.frame
    x = (getattr(estimation, "features", None) or {}).get(k)
    if x is None:  # the estimate kept no features: the estimator steps to the worst sample again
        stream = estimator.stream(vehicle)
        for row in frame.iloc[:k + 1].to_dict("records"):
            stream.step(row)
        x = stream.last_features
    if x is None:
        return None
    sel = estimator.selector_
    z = sel.scaled(x)
    if estimator.method == "nw":
        _, idx, _ = sel.select(z, estimator.selection.k_min, estimator.selection.k_max)
    else:
        _, idx, _ = sel.neighbours(z, estimator.gpr.n_neighbours, estimator.selection.k_max)
    fs = estimator.feature_set
    X = store.X(fs)[idx]
    lo, hi = estimator.lo_, estimator.hi_
    span = np.where(hi > lo, hi - lo, 1.0)
    Xn = (X - lo) / span
    xn = (x - lo) / span
    names = list(fs.columns)
    d = len(names)
    cols = 6
    rows_ = math.ceil(d / cols)
    # inches: title 0.45, box plot 2.4, its rotated labels 0.8, then 1.75 per row of histograms (fixed margins:
    # tight_layout cost more than the drawing)
    width, height = 12.0, 4.0 + 1.75 * rows_
    box_top = 1 - 0.45 / height
    box_bottom = box_top - 2.4 / height

    def make():
        fig = plt.figure(figsize=(width, height))
        return fig, [fig.add_axes((0.85 / width, box_bottom, 1 - 1.05 / width, box_top - box_bottom)),
                     fig.add_axes((0.3 / width, 0.2 / height, 1 - 0.5 / width, box_bottom - 1.0 / height))]

    fig, (ax, hx) = _canvas(("worst point", rows_), make)
    ax.xaxis.set_major_locator(FixedLocator([]))  # boxplot adds its positions and names to fixed ones: none yet
    ax.xaxis.set_major_formatter(FixedFormatter([]))
    ax.boxplot([Xn[:, j] for j in range(d)], tick_labels=names, showfliers=True)
    ax.plot(range(1, d + 1), xn, "r*", ms=10, label="test point")
    ax.set_ylabel("normalised value")
    ax.tick_params(axis="x", rotation=60, labelsize=7)
    ax.legend(fontsize=8)
    ax.set_title(f"{len(idx)} reference points at t = {frame['t'].iloc[k]:.2f} s, |error| = {err[k]:.3f} m/s")
    _histogram_cells(hx, Xn, xn, names, cols)
    return save_figure(fig, path, close=False)


def _histogram_cells(ax, Xn: np.ndarray, xn: np.ndarray, names: Sequence[str], cols: int) -> None:
    """Figure 6.4's histograms as small multiples in one axes: per feature a cell with its 10 equal bins over the
    selection's range (Xn, shape (n, d)), the test point xn (shape (d,)) as a red line (an arrow at the edge
    and its value where it lies outside that range), the range and the largest count written beside it. One axes instead of one per feature: the ticks and axes of 18 panels were
    0.5 of the figure's 0.75 s, and compare draws one per job and log."""
    cell_w, cell_h, gap_x, gap_y = 1.0, 0.62, 0.22, 0.38
    for j, name in enumerate(names):
        row, col = divmod(j, cols)
        x0, y0 = col * (cell_w + gap_x), -row * (cell_h + gap_y)
        values = Xn[:, j]
        lo, hi = float(values.min()), float(values.max())
        if hi - lo < 1e-6:  # (nearly) constant over the selection: one bar around the value
            lo, hi = lo - 1e-3, hi + 1e-3
        counts, edges = np.histogram(values, bins=10, range=(lo, hi))  # 10 equal sub-intervals (Figure 6.4)
        ax.stairs(y0 + cell_h * counts / max(int(counts.max()), 1), x0 + cell_w * (edges - lo) / (hi - lo),
                  baseline=y0, fill=True, color="tab:blue", lw=0)
        ax.plot([x0, x0 + cell_w], [y0, y0], color="0.4", lw=0.6)
        v = float(xn[j])
        if lo <= v <= hi:
            x_test = x0 + cell_w * (v - lo) / (hi - lo)
            ax.plot([x_test, x_test], [y0, y0 + cell_h], color="r", lw=1.2)
        else:  # outside the selection's range: an arrow at the edge it lies beyond, and its value
            right = v > hi
            ax.plot(x0 + cell_w if right else x0, y0 + 0.5 * cell_h, ">" if right else "<", color="r", ms=6)
            ax.text(x0 + 0.5 * cell_w, y0 - 0.04, f"test {v:.3g}", color="r", fontsize=6, va="top", ha="center")
        ax.text(x0, y0 + cell_h + 0.05, f"{name}  (max {int(counts.max())})", fontsize=7, va="bottom")
        ax.text(x0, y0 - 0.04, f"{lo:.4g}", fontsize=6, va="top", ha="left")
        ax.text(x0 + cell_w, y0 - 0.04, f"{hi:.4g}", fontsize=6, va="top", ha="right")
    rows = -(-len(names) // cols)
    ax.set_xlim(-0.02, cols * (cell_w + gap_x) - gap_x + 0.02)
    ax.set_ylim(-(rows - 1) * (cell_h + gap_y) - 0.2, cell_h + 0.25)
    ax.set_axis_off()


def plot_importances(names: Sequence[str], scores: np.ndarray, *, title: str = "", ylabel: str = "|rho|",
                     path=None):
    """Bar chart of per-feature scores like Figures 4.1 and 4.4; saved to ``path`` when given. Returns the figure."""
    fig, ax = plt.subplots(figsize=(max(4.0, 0.45 * len(names) + 1.5), 3.2))
    ax.bar(range(len(names)), np.asarray(scores, dtype=float), color="tab:blue")
    ax.set_xticks(range(len(names)), list(names), rotation=60, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    if path is not None:
        save_figure(fig, path)
    return fig


__all__ = ["estimation_panels", "plot_importances", "worst_point_distribution"]
