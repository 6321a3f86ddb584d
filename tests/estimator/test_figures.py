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

    def keep(fig, path, **_):
        fig.canvas.draw()
        kept.append(fig)
        return path

    monkeypatch.setattr(figures, "save_figure", keep)
    yield kept
    for fig in kept:
        plt.close(fig)
    figures._CANVAS.figures = None  # the next test's figures new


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


def test_panels_drawn_into_the_reused_figure_equal_a_new_figures(store, held_out_logs, tmp_path, monkeypatch):
    """estimation_panels draws every estimate into one figure per thread: after other estimates (another log,
    method, band or none, title or none) its PNG has the pixels of the same estimate in a new figure."""
    import velheal.estimator.figures as figures
    from matplotlib.image import imread

    cases = []
    for (_, df, v), method, title in zip(held_out_logs[:2], ("gpr", "nw"), ("a title", "")):
        frame = KernelEstimator("vy", method).fit(store).predict(df, v)
        cases.append((SimpleNamespace(frame=df), SimpleNamespace(frame=frame, target="vy"), title))
    assert np.isfinite(cases[0][1].frame["lower"]).any() and not np.isfinite(cases[1][1].frame["lower"]).any()

    def pixels(case, name):
        return imread(estimation_panels(*case[:2], tmp_path / name, title=case[2]))

    new = []
    for i, case in enumerate(cases):
        monkeypatch.setattr(figures._CANVAS, "figures", None, raising=False)
        new.append(pixels(case, f"new{i}.png"))
    assert not np.array_equal(new[0], new[1])
    for i in (0, 1, 0, 1):
        np.testing.assert_array_equal(pixels(cases[i], f"again{i}.png"), new[i])


def test_worst_point_figures_drawn_again_equal_a_new_figures(store, held_out_logs, tmp_path, monkeypatch):
    """The worst-point figure is drawn into one figure per thread and layout: after another estimate's (another
    log and method, so other points, counts and title) its PNG has the pixels of a new figure."""
    import velheal.estimator.figures as figures
    from matplotlib.image import imread

    cases = []
    for (_, df, v), method in zip(held_out_logs[:2], ("gpr", "nw")):
        est = KernelEstimator("vy", method).fit(store)
        cases.append((SimpleNamespace(frame=df), SimpleNamespace(frame=est.predict(df, v), target="vy"), est, v))

    def pixels(case, name):
        test, estimation, est, v = case
        return imread(worst_point_distribution(test, estimation, est, store, v, tmp_path / name))

    new = []
    for i, case in enumerate(cases):
        monkeypatch.setattr(figures._CANVAS, "figures", None, raising=False)
        new.append(pixels(case, f"new{i}.png"))
    assert not np.array_equal(new[0], new[1])
    for i in (0, 1, 0):
        np.testing.assert_array_equal(pixels(cases[i], f"again{i}.png"), new[i])
