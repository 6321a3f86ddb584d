import math

import numpy as np
import pandas as pd
import pytest

from velheal.estimator.metrics import evaluate


def test_evaluate_matches_hand_computed_figures():
    frame = pd.DataFrame({"estimate": [0.0, 1.0, 2.0, 4.0, 9.0], "lower": [-1, 0.5, 2.5, 3.0, 0],
                          "upper": [1, 1.5, 3.0, 5.0, 0], "valid": [True, True, True, True, False]})
    m = evaluate([0.0, 1.0, 2.0, 3.0, 100.0], frame)
    assert m["n_points"] == 4
    assert m["rmse"] == pytest.approx(0.5)
    assert m["max_abs_err"] == pytest.approx(1.0)
    assert m["r2"] == pytest.approx(1 - 1 / 5)
    assert m["coverage"] == pytest.approx(0.75)


def test_nw_frames_have_no_coverage():
    frame = pd.DataFrame({"estimate": [1.0], "lower": [np.nan], "upper": [np.nan]})
    assert math.isnan(evaluate([1.0], frame)["coverage"])
