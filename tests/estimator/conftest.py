"""Shared fixtures: short bicycle-model logs (eq. 4.4) of three Table 6.1 vehicles and a store built from two."""

import numpy as np
import pytest

from velheal.estimator import ReferenceStore
from tools.synthetic import THESIS_VEHICLES, simulate, steering

REF_VEHICLES = ("D-class", "Chevrolet Equinox")
HELD_OUT = "C-class"


def short_logs(vehicle_name, seed, kinds=("step", "sine", "lane_change", "slalom"), speeds=(12.0, 22.0),
               amplitudes=(0.6, 1.6), duration_s=5.0):
    v = THESIS_VEHICLES[vehicle_name]
    rng = np.random.default_rng(seed)
    logs = []
    for kind in kinds:
        for u0 in speeds:
            for amp in amplitudes:
                swa = steering(kind, duration_s, amp * v.steering_ratio / 17.0, freq_hz=float(rng.uniform(0.4, 0.6)))
                df = simulate(v, swa, u0, noise=0.5, seed=int(rng.integers(1 << 30)), substeps=2)
                logs.append((f"{vehicle_name}-{kind}-{u0:g}-{amp:g}", df, v))
    return logs


@pytest.fixture(scope="session")
def ref_logs():
    return [log for i, name in enumerate(REF_VEHICLES) for log in short_logs(name, seed=i)]


@pytest.fixture(scope="session")
def held_out_logs():
    return short_logs(HELD_OUT, seed=7, kinds=("sine", "lane_change"), speeds=(15.0,), amplitudes=(1.0,))


@pytest.fixture(scope="session")
def store(ref_logs):
    return ReferenceStore.build([d for _, d, _ in ref_logs], [v for _, _, v in ref_logs],
                                tests=[n for n, _, _ in ref_logs])


def _wheels_and_bicycle(filt, frame, steering_ratio):
    """Run a FusedFilter through ``frame`` with its wheel and bicycle-model corrections only (no kernel);
    returns the state after every row, shape (n, n_states)."""
    states = []
    for row in frame.itertuples():
        omega = [row.omega_fl, row.omega_fr, row.omega_rl, row.omega_rr]
        delta = row.swa / steering_ratio
        if not filt.started:
            filt.start(omega, delta, row.yaw_rate)
        else:
            filt.predict(row.ax, row.ay, row.yaw_rate)
        filt.update_wheels(omega, delta, row.yaw_rate, row.ax)
        filt.update_bicycle(delta, row.ay, row.yaw_rate)
        states.append(filt.x.copy())
    return np.array(states)


@pytest.fixture(scope="session")
def wheels_and_bicycle():
    """The fused filter without a kernel, sample by sample: ``wheels_and_bicycle(filt, frame, steering_ratio)``."""
    return _wheels_and_bicycle
