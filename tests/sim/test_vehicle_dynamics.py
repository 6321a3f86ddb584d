"""The MuJoCo vehicle against theory: straight running, linear range, friction limit, stops, determinism."""

import hashlib
import io
import math

import numpy as np
import pytest

from velheal.models.logio import load_vehicle
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, StopConditions, simulate


@pytest.fixture(scope="module")
def equinox():
    return load_vehicle("chevrolet_equinox")


def test_straight_line_keeps_zero_lateral_velocity_and_free_rolling(equinox):
    res = simulate(Run(equinox, M.straight(80, 6.0), Road.uniform(0.9)))
    f = res.frame[res.frame.t > 1.0]
    assert res.status == "ok"
    assert f.vy.abs().max() < 0.01
    for c in ("fl", "fr", "rl", "rr"):
        ratio = equinox.wheel_radius_m * f[f"omega_{c}"] / f.vx
        assert np.all(np.abs(ratio - 1.0) < 0.01)
    assert abs(f.vx.mean() - 80 / 3.6) < 0.05


# columns: preset, speed_kph
STEP_CASES = [(name, kph) for name in ("chevrolet_equinox", "c_class_hatchback", "e_class")
              for kph in (40, 60, 80, 100)]


@pytest.mark.parametrize("preset,speed_kph", STEP_CASES)
def test_small_step_steer_matches_linear_bicycle_model(preset, speed_kph):
    """Steady yaw-rate gain within 10 % of u / (L + K_us u^2) and ay = u r within 5 %."""
    v = load_vehicle(preset)
    swa_deg = 15.0 * 60.0 / speed_kph  # about 1-2 m/s^2: the linear range
    res = simulate(Run(v, M.step_steer(speed_kph, swa_deg, 6.0), Road.uniform(0.9)))
    ss = res.frame[res.frame.t > 4.5]
    u = speed_kph / 3.6
    delta = math.radians(swa_deg) / v.steering_ratio
    linear_gain = u / (v.wheelbase_m + v.understeer_gradient_rad_per_mps2 * u * u)
    assert ss.yaw_rate.mean() / delta == pytest.approx(linear_gain, rel=0.10)
    assert ss.ay.mean() == pytest.approx((ss.vx * ss.yaw_rate).mean(), rel=0.05)
    assert ss.yaw_rate.std() < 0.01 * abs(ss.yaw_rate.mean())  # settled


@pytest.mark.parametrize("mu", [0.5, 0.9])
def test_ramp_steer_lateral_acceleration_limit_is_mu_g(equinox, mu):
    res = simulate(Run(equinox, M.ramp_steer(60, 10.0, 30.0), Road.uniform(mu)))
    ay_max = res.frame.ay.abs().max()
    assert 0.85 * mu * 9.81 <= ay_max <= 1.05 * mu * 9.81


def test_harsh_flick_ends_on_a_stop_condition_without_nan(equinox):
    res = simulate(Run(equinox, M.flick(80, 120, 1.5), Road.uniform(0.6), StopConditions()))
    assert res.status == "stopped"
    assert res.stop_reason in {"vy_max", "yaw_rate_max", "wheel_lift"}
    assert 1.0 < res.stop_time_s < 6.0
    assert (res.frame.stop_reason == res.stop_reason).all()
    assert not res.frame.drop(columns="stop_reason").isna().any().any()
    assert res.frame.t.iloc[-1] <= res.stop_time_s + 1e-9


def _bytes(frame):
    buf = io.BytesIO()
    frame.to_parquet(buf, index=False)
    return hashlib.sha256(buf.getvalue()).hexdigest()


def test_same_inputs_give_the_same_bytes(equinox):
    run = Run(equinox, M.lane_change(80, 60.0), Road.uniform(0.7))
    assert _bytes(simulate(run).frame) == _bytes(simulate(run).frame)


def test_vehicles_in_one_batch_do_not_interact(equinox):
    """A vehicle's result is the same alone and beside others (one of which spins out)."""
    calm = Run(equinox, M.lane_change(80, 60.0), Road.uniform(0.9), name="calm")
    wild = Run(load_vehicle("c_class"), M.flick(100, 200, 2.0), Road.uniform(0.4), StopConditions(), name="wild")
    alone = simulate(calm).frame
    together = simulate([wild, calm, wild])[1].frame
    cols = ["vx", "vy", "yaw_rate", "ay", "fz_fl"]
    np.testing.assert_array_equal(together[cols].to_numpy(), alone[cols].to_numpy())  # bit for bit


def test_a_run_with_non_finite_input_fails_alone(equinox):
    calm = Run(equinox, M.lane_change(80, 60.0), Road.uniform(0.9), name="calm")
    broken = Run(equinox, M.Maneuver("nan", M.SteerSamples((0.0, 1.0, 2.0), (0.0, float("nan"), 0.0)),
                                     M.ConstantSpeed(60), 3.0), name="broken")
    alone = simulate(calm).frame
    res = simulate([broken, calm])
    assert res[0].status == "failed" and "non-finite swa" in res[0].stop_reason
    np.testing.assert_array_equal(res[1].frame[["vx", "vy"]].to_numpy(), alone[["vx", "vy"]].to_numpy())


def test_a_wheel_spun_beyond_a_logged_tests_range_stops_the_run(equinox):
    from velheal.sim.simulator import DriverSettings

    rwd = equinox.replace(drivetrain="rwd", max_drive_accel_g=1.5, power_to_mass_w_per_kg=400.0)
    launch = M.Maneuver("burnout", M.NoSteer(), M.SpeedPoints((0, 0.5, 3), (5, 5, 150)), 20.0)
    res = simulate(Run(rwd, launch, Road.uniform(0.1), driver=DriverSettings(traction_control=False)))
    assert res.stop_reason == "wheel_spin"
    omega = res.frame[["omega_rl", "omega_rr"]].abs().to_numpy().max()
    assert omega * equinox.wheel_radius_m <= 100.0


def test_split_mu_braking_yaws_toward_the_high_friction_side(equinox):
    braking = M.Maneuver("braking", M.NoSteer(), M.SpeedPoints((0, 1, 4), (80, 80, 20)), 4.0)
    res = simulate(Run(equinox, braking, Road.split(mu_left=0.9, mu_right=0.2)))
    f = res.frame[(res.frame.t > 1.2) & (res.frame.t < 3.0)]
    assert (f.mu_fl == 0.9).all() and (f.mu_fr == 0.2).all()
    assert f.yaw_rate.mean() > 0.01  # more braking force on the left: the car turns left (positive r)


def test_friction_change_takes_effect_at_its_time(equinox):
    res = simulate(Run(equinox, M.ramp_steer(60, 10.0, 20.0), Road.change(8.0, 0.9, 0.3)))
    f = res.frame
    assert (f[f.t < 7.99].mu_rl == 0.9).all() and (f[f.t > 8.01].mu_rl == 0.3).all()
    assert f[f.t > 10].ay.abs().max() <= 1.05 * 0.3 * 9.81


def test_start_from_standstill_and_stop_again_stays_finite(equinox):
    profile = M.Maneuver("launch", M.StepSteer(90.0, 2.0, 0.5), M.SpeedPoints((0, 1, 5, 8, 12), (0, 0, 40, 0, 0)),
                         12.0)
    res = simulate(Run(equinox, profile, Road.uniform(0.9)))
    f = res.frame
    assert res.status == "ok"
    assert np.isfinite(f.drop(columns="stop_reason").to_numpy()).all()
    assert f[f.t > 11.5].vx.abs().max() < 0.3
    assert f.vx.max() > 35 / 3.6


def test_normal_loads_sum_to_weight_and_transfer_in_a_turn(equinox):
    res = simulate(Run(equinox, M.step_steer(60, 60, 6.0), Road.uniform(0.9)))
    ss = res.frame[res.frame.t > 4.5]
    fz = ss[["fz_fl", "fz_fr", "fz_rl", "fz_rr"]].to_numpy()
    assert fz.sum(axis=1).mean() == pytest.approx(equinox.mass_kg * 9.81, rel=0.01)
    # turning left: the right (outer) wheels carry more; transfer ~ m ay h / T_w within 25 %
    transfer = (fz[:, 1] + fz[:, 3] - fz[:, 0] - fz[:, 2]).mean() / 2
    expected = equinox.mass_kg * ss.ay.mean() * equinox.cg_height_m / equinox.track_m
    assert transfer == pytest.approx(expected, rel=0.25)


def test_steering_rate_limit_slows_the_road_wheel_angle(equinox):
    from velheal.sim.simulator import DriverSettings

    fast = simulate(Run(equinox, M.step_steer(60, 90, 3.0), Road.uniform(0.9)))
    slow = simulate(Run(equinox, M.step_steer(60, 90, 3.0), Road.uniform(0.9),
                        driver=DriverSettings(steer_rate_limit_deg_s=100.0)))
    rate = np.abs(np.diff(slow.frame.delta)) / 0.025 * equinox.steering_ratio
    assert np.degrees(rate.max()) <= 100.0 * 1.10  # the servo lags the limited command and catches up
    assert np.degrees(np.abs(np.diff(fast.frame.delta)).max() / 0.025 * equinox.steering_ratio) > 200.0


def test_independent_planar_model_agrees_on_a_moderate_double_lane_change(equinox):
    """MuJoCo vs the solve_ivp two-track model (tools.planar) with the same Fiala tires: 0.05 m/s RMS in vy.

    The planar model has no roll motion, so its vy is compared with the lateral velocity of the point of the
    roll axis under the CG, vy + (h - h_ra) p (the CG's own vy carries the roll-rate term -(h - h_ra) p).
    """
    from tools.planar import simulate_planar

    res = simulate(Run(equinox, M.lane_change(80, 45.0, double=True), Road.uniform(0.9)))
    f = res.frame
    assert f.ay.abs().max() > 4.0  # moderate: well into the non-linear range of the tire
    ref = simulate_planar(equinox, f.t.to_numpy(), f.swa.to_numpy(), 0.9, 80 / 3.6)
    p = np.gradient(f.roll.to_numpy(), f.t.to_numpy())
    vy_axis = f.vy.to_numpy() + (equinox.cg_height_m - equinox.roll_axis_height_m) * p
    assert np.sqrt(np.mean((ref.vy.to_numpy() - vy_axis) ** 2)) <= 0.05
    assert np.sqrt(np.mean((ref.yaw_rate.to_numpy() - f.yaw_rate.to_numpy()) ** 2)) <= 0.01
    assert np.sqrt(np.mean((ref.yaw_rate.to_numpy() - f.yaw_rate.to_numpy()) ** 2)) <= 0.02


def test_optional_sensor_noise_corrupts_measurements_only_and_is_seeded(equinox):
    from velheal.models.sensors import SensorNoise

    base = Run(equinox, M.lane_change(80, 45.0), Road.uniform(0.9))
    clean = simulate(base).frame
    noisy = [simulate(Run(equinox, base.maneuver, base.road, sensor_noise=SensorNoise(), seed=s)).frame
             for s in (1, 1, 2)]
    np.testing.assert_array_equal(noisy[0]["vy"].to_numpy(), clean["vy"].to_numpy())  # truth untouched
    assert not np.array_equal(noisy[0]["ay"].to_numpy(), clean["ay"].to_numpy())
    assert np.abs(noisy[0]["ay"] - clean["ay"]).mean() < 0.5  # automotive grade: small
    assert _bytes(noisy[0]) == _bytes(noisy[1]) and _bytes(noisy[0]) != _bytes(noisy[2])
