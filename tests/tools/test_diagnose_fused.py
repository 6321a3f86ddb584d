"""The fused-filter trace of tools/diagnose_fused.py: its instrumentation records the filter without changing it."""

import numpy as np
import pytest

from velheal.estimator import ReferenceStore
from velheal.estimator.fused import FusedEstimator
from velheal.healing.constants import vehicle_constants
from velheal.models.logio import data_root, read_log
from tools.diagnose_fused import STANFORD, band_table, trace
from tools.synthetic import THESIS_VEHICLES, simulate, steering


@pytest.fixture(scope="module")
def fused():
    v = THESIS_VEHICLES["D-class"]
    frames = [simulate(v, steering(kind, 5.0, 0.1 * v.steering_ratio), u0, noise=0.5, seed=i, substeps=2)
              for i, (kind, u0) in enumerate([("step", 15.0), ("sine", 25.0), ("lane_change", 20.0)])]
    return FusedEstimator("nw").fit(ReferenceStore.build(frames, [v] * 3, tests=["a", "b", "c"]))


@pytest.fixture(scope="module")
def stanford():
    test = read_log(data_root() / "real" / f"{STANFORD}.parquet", require=("vx", "vy"))
    f = test.frame
    return f[(f["t"] >= 200.0) & (f["t"] < 212.0)].reset_index(drop=True), test.vehicle


def test_trace_is_the_estimate_it_records(fused, stanford):
    frame, vehicle = stanford
    tr = trace(fused, frame, vehicle)
    out = fused.predict(frame, vehicle_constants(vehicle), axle_stiffness_n_per_rad=vehicle.axle_cornering_stiffness)
    np.testing.assert_array_equal(tr["vy"].to_numpy(), out["vy_est"].to_numpy())
    np.testing.assert_array_equal(tr["kernel_vy"].to_numpy(), out["kernel_vy"].to_numpy())
    assert tr["bike_refused"].sum() <= out.attrs["rejected"]  # the gates' refusals: the bicycle's and the wheels'
    assert np.isfinite(tr["kernel_sigma"]).all() and (tr["kernel_sigma"] > 0).all()
    # a correction the gate let through moved vy; a refused one did not
    refused = tr["bike_refused"].to_numpy(bool)
    assert np.all(tr["dvy_bike"].to_numpy()[refused] == 0.0)


def test_band_table_shares_add_up(fused, stanford):
    frame, vehicle = stanford
    rows = band_table(trace(fused, frame, vehicle))[2:]
    shares = [float(r.split("|")[6]) for r in rows]
    assert sum(shares) == pytest.approx(1.0, abs=0.02)  # rounded to 2 digits per band
