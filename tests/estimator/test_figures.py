"""The estimator's figures are laid out with fixed margins (no ``tight_layout``): every panel, with its tick
labels, axis labels and title, must still lie inside the figure and clear of the other panels."""

from types import SimpleNamespace

import numpy as np
import pytest

from velheal.estimator import KernelEstimator
from velheal.estimator.figures import estimation_panels, methods_overlay, worst_point_distribution
from velheal.plotting import plt


@pytest.fixture
def drawn(monkeypatch):
    """The figures each function saves, kept open (save_figure closes them) so that their layout can be read."""
    import velheal.estimator.figures as figures

    kept = []

    def keep(fig, path):
        fig.canvas.draw()
        kept.append(fig)
        return path

    monkeypatch.setattr(figures, "save_figure", keep)
    yield kept
    for fig in kept:
        plt.close(fig)


def _boxes(fig):
    renderer = fig.canvas.get_renderer()
    return [ax.get_tightbbox(renderer) for ax in fig.axes]


def _assert_clear_layout(fig):
    width, height = fig.canvas.get_width_height()
    boxes = _boxes(fig)
    for i, b in enumerate(boxes):
        assert b.x0 >= -1 and b.y0 >= -1 and b.x1 <= width + 1 and b.y1 <= height + 1, f"panel {i} leaves the figure"
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i], boxes[j]
            overlap_x = min(a.x1, b.x1) - max(a.x0, b.x0)
            overlap_y = min(a.y1, b.y1) - max(a.y0, b.y0)
            assert min(overlap_x, overlap_y) <= 1, f"panels {i} and {j} overlap"


def _estimate(store, held_out_logs, method):
    name, df, v = held_out_logs[0]
    frame = KernelEstimator("vy", method).fit(store).predict(df, v)
    return SimpleNamespace(name=name, frame=df, vehicle=v), SimpleNamespace(frame=frame, target="vy"), v


@pytest.mark.parametrize("title", ["", "a title as long as the compare command writes one, vy"])
def test_estimation_panels_stay_inside_the_figure_and_apart(store, held_out_logs, drawn, tmp_path, title):
    test, est, _ = _estimate(store, held_out_logs, "gpr")
    estimation_panels(test, est, tmp_path / "p.png", title=title)
    _assert_clear_layout(drawn[-1])


def test_methods_overlay_stays_inside_the_figure_and_apart(store, held_out_logs, drawn, tmp_path):
    test, est, _ = _estimate(store, held_out_logs, "nw")
    frame = est.frame.assign(lower=est.frame["estimate"] - 0.1, upper=est.frame["estimate"] + 0.1)
    methods_overlay(test, [("nw / base", est.frame), ("fused-nw / base", frame)], "vy", tmp_path / "o.png",
                    title="log: every method and reference, vy")
    _assert_clear_layout(drawn[-1])


@pytest.mark.parametrize("method", ["nw", "gpr"])
def test_worst_point_distribution_stays_inside_the_figure_and_apart(store, held_out_logs, drawn, tmp_path,
                                                                    method):
    name, df, v = held_out_logs[0]
    est = KernelEstimator("vy", method).fit(store)
    frame = est.predict(df, v)
    worst_point_distribution(SimpleNamespace(frame=df), SimpleNamespace(frame=frame, target="vy"), est, store, v,
                             tmp_path / "w.png")
    fig = drawn[-1]
    names = list(est.feature_set.columns)
    assert len(fig.axes) == 2  # the box plot, and the histograms' cells in one axes
    hist = [p for p in fig.axes[1].patches if type(p).__name__ == "StepPatch"]
    assert len(hist) == len(names)  # one histogram per feature
    texts = " ".join(t.get_text() for t in fig.axes[1].texts)
    assert all(f"{n}  (max " in texts for n in names)
    _assert_clear_layout(fig)
    assert np.isfinite([b.width for b in _boxes(fig)]).all()


@pytest.mark.parametrize("method", ["nw", "gpr"])
def test_worst_point_figure_from_kept_features_equals_stepping_again(store, held_out_logs, drawn, tmp_path, method):
    """compare keeps each estimate's query features so that the worst-point figure need not step the estimator
    to the worst sample again: both ways draw the same test point and the same selected reference points."""
    _, df, v = held_out_logs[0]
    est = KernelEstimator("vy", method).fit(store)
    kept: dict = {}
    frame = est.predict(df, v, features=kept)
    test, plain = SimpleNamespace(frame=df), SimpleNamespace(frame=frame, target="vy")
    worst_point_distribution(test, plain, est, store, v, tmp_path / "a.png")
    worst_point_distribution(test, SimpleNamespace(frame=frame, target="vy", features=kept), est, store, v,
                             tmp_path / "b.png")
    a, b = drawn[-2], drawn[-1]
    star_a, star_b = (np.asarray(f.axes[0].lines[-1].get_ydata()) for f in (a, b))
    np.testing.assert_array_equal(star_a, star_b)
    assert a.axes[0].get_title() == b.axes[0].get_title()  # the count of points, t and |error|
    np.testing.assert_array_equal(np.asarray(a.canvas.buffer_rgba()), np.asarray(b.canvas.buffer_rgba()))
