"""Healed stores: additions keep their weight but cannot outnumber the base; the thesis's merge is selectable."""

import numpy as np
import pandas as pd
from hypothesis import given
from hypothesis import strategies as st

from velheal.healing.reference import MAX_ADDED_SHARE, cap_additions


@given(st.integers(0, 3000), st.integers(1, 5000), st.floats(0.01, 1.0))
def test_cap_keeps_at_most_the_share_of_the_base_in_order(n_added, n_base, share):
    added = pd.DataFrame({"i": np.arange(n_added)})
    kept = cap_additions(added, n_base, share, seed=3)
    assert len(kept) == min(n_added, int(share * n_base))
    assert np.all(np.diff(kept["i"].to_numpy()) > 0)  # a subset in the original order


def test_additions_below_the_cap_are_kept_whole():
    added = pd.DataFrame({"i": np.arange(500)})
    pd.testing.assert_frame_equal(cap_additions(added, 100_000, MAX_ADDED_SHARE, seed=0), added)


def test_cap_is_seeded():
    added = pd.DataFrame({"i": np.arange(10_000)})
    a, b = (cap_additions(added, 20_000, 0.2, seed=7) for _ in range(2))
    pd.testing.assert_frame_equal(a, b)
    assert not cap_additions(added, 20_000, 0.2, seed=8).equals(a)


def test_zero_share_means_no_cap():
    added = pd.DataFrame({"i": np.arange(10)})
    assert len(cap_additions(added, 1, 0.0, seed=0)) == 10


def _clean_log():
    from velheal.models.logio import data_root, read_log

    return read_log(data_root() / "logs" / "lat2_step_steer_70kph.parquet")


def test_sensor_noise_on_store_rows_corrupts_the_features_not_the_truth():
    from velheal.healing.reference import rows_of_frame
    from velheal.models.sensors import SensorNoise

    test = _clean_log()
    frame = test.frame.iloc[:200]
    clean = rows_of_frame(frame, test.vehicle, "a", "regen", 0.9)
    noisy = rows_of_frame(frame, test.vehicle, "a", "regen", 0.9, noise=SensorNoise(), seed=1)
    for col in ("vx", "vy", "prev", "u"):  # truth: targets, previous v_y, u from the logged vx
        np.testing.assert_array_equal(clean[col].to_numpy(), noisy[col].to_numpy())
    feature = "ay_g"
    error = noisy[feature].to_numpy() - clean[feature].to_numpy()
    assert 0.0 < np.std(error) < 0.05  # of g: automotive-grade accelerometer noise and bias
    pd.testing.assert_frame_equal(noisy, rows_of_frame(frame, test.vehicle, "a", "regen", 0.9,
                                                       noise=SensorNoise(), seed=1))
    other = rows_of_frame(frame, test.vehicle, "b", "regen", 0.9, noise=SensorNoise(), seed=1)
    assert not np.array_equal(other[feature].to_numpy(), noisy[feature].to_numpy())  # seeded per test name
