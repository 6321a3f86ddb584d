"""The figure writer every package shares: matplotlib on the Agg backend, PNGs written atomically.

A bottom layer: it imports only :mod:`velheal.atomic`, so any package may draw its own figures with it.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend)


def save_figure(fig, path: str | Path, *, close: bool = True) -> Path:
    """Write ``fig`` to ``path`` (PNG, no software stamp, so the same figure gives the same bytes) through the one
    atomic writer (:func:`velheal.atomic.replacing`), and close it (``close=False``: a figure drawn again, such
    as :func:`velheal.estimator.figures.estimation_panels`'s)."""
    from velheal.atomic import replacing

    path = Path(path)
    try:
        with replacing(path) as fh:
            fig.savefig(fh, format="png", dpi=110, metadata={"Software": None}, pil_kwargs={"compress_level": 1})
    finally:
        if close:
            plt.close(fig)
    return path


__all__ = ["plt", "save_figure"]
