"""Figures of the thesis's kind, drawn with matplotlib (Agg) into PNG files."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110, metadata={"Software": None})
    plt.close(fig)
    tmp.replace(path)
    return path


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
    return _save(fig, path)
