"""The figure writer every package shares: matplotlib on the Agg backend, PNGs written atomically.

A bottom layer: it imports nothing of velheal, so any package may draw its own figures with it.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend)


def save_figure(fig, path: str | Path) -> Path:
    """Write ``fig`` to ``path`` (PNG, no software stamp, so the same figure gives the same bytes) through a
    temporary file in the same folder renamed into place, and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    try:
        fig.savefig(tmp, dpi=110, metadata={"Software": None})
        tmp.replace(path)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path


__all__ = ["plt", "save_figure"]
