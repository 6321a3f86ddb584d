"""Min–max normalisation (eq. 3.12) and correlation-based feature importance (eqs. 3.10, 3.13).

Importance variants (all normalised to sum 1 as eq. 3.13):
``pearson``       |rho(x_i, y)|, the thesis;
``pearson_abs``   max(|rho(x_i, y)|, |rho(x_i, |y|)|): also sees sign-symmetric dependence (speed vs signed v_y);
``spearman``      |rank correlation(x_i, y)|;
``spearman_abs``  max of the rank correlations with y and |y|.
"""

from __future__ import annotations

import numpy as np

VARIANTS = ("pearson", "pearson_abs", "spearman", "spearman_abs")


def minmax_bounds(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column minima and maxima of X (shape (n, d)); NaN rows are refused."""
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or len(X) == 0:
        raise ValueError("minmax_bounds: need a non-empty 2-D array")
    if not np.all(np.isfinite(X)):
        raise ValueError("minmax_bounds: non-finite values")
    return X.min(axis=0), X.max(axis=0)


def span(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """max - min, with 1 for constant columns (which then normalise to 0)."""
    s = np.asarray(hi, dtype=float) - np.asarray(lo, dtype=float)
    return np.where(s > 0, s, 1.0)


def normalise(X: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Eq. 3.12 read as X' = (X - min) / (max - min), mapping the store's range onto [0, 1]."""
    return (np.asarray(X, dtype=float) - lo) / span(lo, hi)


def pearson(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample Pearson correlation (eq. 3.10) of each column of X (shape (n, d)) with y (shape (n,)); 0 if constant."""
    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    xc = X - X.mean(axis=0)
    yc = y - y.mean()
    # einsum's own loops, not BLAS: a threaded BLAS sums in an order that follows its thread count, and these
    # scores go into every store's manifest and its estimators' weights (the same bytes on any machine)
    num = np.einsum("ij,i->j", xc, yc)
    den = np.sqrt(np.einsum("ij,ij->j", xc, xc)) * np.sqrt(np.einsum("i,i->", yc, yc))
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.where(den > 0, num / den, 0.0)
    return rho


def spearman_ranks(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ranks the ``spearman`` variants correlate: of each column of X (shape (n, d)), of y and of |y|."""
    from scipy.stats import rankdata  # here, not at the top: scipy.stats costs 0.6 s of every estimator import

    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    return np.apply_along_axis(rankdata, 0, X), rankdata(y), rankdata(np.abs(y))


def correlation(X: np.ndarray, y: np.ndarray, variant: str = "pearson", *,
                ranks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Unsigned correlation scores (shape (d,)) of the chosen variant, before normalisation. ``ranks``: the
    :func:`spearman_ranks` of the same X and y, when the caller scores several variants (ranking costs most)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown importance variant {variant!r}; known: {', '.join(VARIANTS)}")
    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    if variant.startswith("spearman"):
        X, ranks_y, ranks_abs = spearman_ranks(X, y) if ranks is None else ranks
    else:
        ranks_y, ranks_abs = y, np.abs(y)
    score = np.abs(pearson(X, ranks_y))
    if variant.endswith("_abs"):
        score = np.maximum(score, np.abs(pearson(X, ranks_abs)))
    return score


def normalised_importance(score: np.ndarray) -> np.ndarray:
    """Eq. 3.13's normalisation of correlation scores (shape (d,)): F_i = s_i / sum_i s_i; uniform if all are 0."""
    total = score.sum()
    return score / total if total > 0 else np.full(len(score), 1.0 / len(score))


def importance(X: np.ndarray, y: np.ndarray, variant: str = "pearson") -> np.ndarray:
    """Eq. 3.13: F_i = |rho_i| / sum_i |rho_i| (shape (d,)); uniform if every score is 0."""
    return normalised_importance(correlation(X, y, variant))


__all__ = [
    "VARIANTS",
    "correlation",
    "importance",
    "minmax_bounds",
    "normalise",
    "normalised_importance",
    "pearson",
    "span",
    "spearman_ranks",
]
