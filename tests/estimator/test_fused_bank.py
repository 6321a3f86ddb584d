"""The fused filter on a simulated 3 deg bank with planted sensor offsets: its bias states take up offset + gravity
and vy is recovered, with the shipped (fitted) noise settings and no vy information but the wheels and the bicycle
model (no kernel: the offsets must come out of the physics, not out of a store)."""

import math

import numpy as np
import pytest

from velheal.estimator.features import G_MPS2
from velheal.estimator.fused import FusedFilter, FusedNoise
from velheal.healing.constants import vehicle_constants
from velheal.models.logio import load_vehicle
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, simulate

BANK_RAD = math.radians(3.0)
B_AX, B_AY, B_R = 0.08, -0.12, math.radians(0.3)  # planted accelerometer (m/s^2) and gyro (rad/s) offsets


MANEUVER = M.Maneuver("slalom with speed changes", M.SineSteer(15.0, 0.4, cycles=10, t_start_s=2.0),
                      M.SpeedPoints((0.0, 8.0, 16.0, 24.0, 30.0), (50.0, 90.0, 60.0, 85.0, 70.0)), 30.0)
LATE_S = 15.0  # converged by then


@pytest.fixture(scope="module")
def banked():
    """D-class slalom (|ay| < 2.7 m/s^2: where the linear bicycle model holds) on a 3 deg bank (left up) with the
    speed swinging 50-90 kph; clean sensors, then the planted offsets added to ax, ay, yaw_rate. Also the same
    run on a level road with no offsets."""
    v = load_vehicle("d_class")
    tilted, level = simulate([Run(v, MANEUVER, Road.uniform(0.9).tilted(bank_rad=BANK_RAD)),
                              Run(v, MANEUVER, Road.uniform(0.9))])
    assert tilted.status == level.status == "ok"
    f = tilted.frame.copy()
    f["ax"] += B_AX
    f["ay"] += B_AY
    f["yaw_rate"] += B_R
    return v, f, level.frame


def run_filter(run, vehicle, frame, noise=FusedNoise()):
    """The fused filter's prediction, wheel and bicycle corrections on every row (``run``: the
    ``wheels_and_bicycle`` fixture): states, shape (n, n_states)."""
    filt = FusedFilter(vehicle_constants(vehicle), noise, axle_stiffness_n_per_rad=vehicle.axle_cornering_stiffness)
    return run(filt, frame, vehicle.steering_ratio)


def _vy_rms(x, frame):
    late = frame["t"].to_numpy() > LATE_S
    return float(np.sqrt(np.mean((x[late, 1] - frame["vy"].to_numpy()[late]) ** 2)))


def test_bias_states_converge_to_the_planted_offsets_plus_the_banks_gravity(banked, wheels_and_bicycle):
    vehicle, f, level = banked
    x = run_filter(wheels_and_bicycle, vehicle, f)
    late = f["t"].to_numpy() > LATE_S
    b_ax, b_ay, b_r = (x[late, i].mean() for i in (2, 3, 4))
    assert b_ay == pytest.approx(B_AY + G_MPS2 * math.sin(BANK_RAD), abs=0.05)  # 0.393 m/s^2: offset + bank
    assert b_ax == pytest.approx(B_AX, abs=0.02)
    assert b_r == pytest.approx(B_R, abs=math.radians(0.1))
    # vx well inside the 0.083 m/s (0.022 with the both-axle bicycle correction, 0.036 with the rear
    # axle's that an understeering car like this one gets: the rear slip's 1/vx couples vx)
    assert np.sqrt(np.mean((x[late, 0] - f["vx"].to_numpy()[late]) ** 2)) < 0.045
    # vy as good as on the level road without offsets (where the bicycle model's own mismatch is all there is)
    rms_bank, rms_level = _vy_rms(x, f), _vy_rms(run_filter(wheels_and_bicycle, vehicle, level), level)
    assert rms_bank < 0.045
    assert rms_bank < rms_level + 0.01


def test_without_the_bias_states_the_bank_and_offsets_spoil_vy(banked, wheels_and_bicycle):
    """The same filter with the offsets frozen at zero (no bias states): vy is off by far more, so the test above
    checks what the bias states learned."""
    vehicle, f, _level = banked
    frozen = FusedNoise(q_bias_a_mps2_rts=0.0, q_bias_r_radps_rts=0.0, p0_bias_a_mps2=1e-9, p0_bias_r_radps=1e-9)
    run = wheels_and_bicycle
    assert _vy_rms(run_filter(run, vehicle, f, frozen), f) > 3 * _vy_rms(run_filter(run, vehicle, f), f)
