"""Road bank and grade (gravity tilted in the heading frame) against theory: what the accelerometer reads at rest
and at constant speed, the tire force a banked turn needs, the drive force a grade needs, and level = untouched."""

import math

import numpy as np
import pytest

from velheal.models.logio import load_vehicle
from velheal.models.tire import V_REG_MPS
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, road_specific_force, simulate

G = 9.81
PHI = math.radians(3.0)
THETA = math.radians(3.0)
SPEED_KPH = 60.0
SWA_DEG = 15.0  # about 1.4 m/s^2 at 60 kph: the linear range
SWA_SMALL_DEG = 10.0  # the level handling curve's second point


@pytest.fixture(scope="module")
def equinox():
    return load_vehicle("chevrolet_equinox")


@pytest.fixture(scope="module")
def runs(equinox):
    """Every case in one batch (one model, one compiled loop): name -> settled frame (t > 5 s)."""
    level = Road.uniform(0.9)
    cases = {
        "rest_level": (M.straight(0, 10.0), level),
        "rest_bank": (M.straight(0, 10.0), level.tilted(bank_rad=PHI)),
        "rest_bank_grade": (M.straight(0, 10.0), level.tilted(bank_rad=PHI, grade_rad=THETA)),
        "cruise_level": (M.straight(SPEED_KPH, 10.0), level),
        "cruise_grade": (M.straight(SPEED_KPH, 10.0), level.tilted(grade_rad=THETA)),
        "cruise_bank": (M.straight(SPEED_KPH, 10.0), level.tilted(bank_rad=PHI)),
        "turn_level": (M.step_steer(SPEED_KPH, SWA_DEG, 10.0), level),
        "turn_level_small": (M.step_steer(SPEED_KPH, SWA_SMALL_DEG, 10.0), level),
        "turn_bank": (M.step_steer(SPEED_KPH, SWA_DEG, 10.0), level.tilted(bank_rad=-PHI)),  # inside (left) down
    }
    results = simulate([Run(equinox, man, road, name=name) for name, (man, road) in cases.items()])
    assert all(r.status == "ok" for r in results)
    return {r.run.name: r.frame for r in results}


def settled(frame):
    return frame[frame.t > 5.0]


def test_level_road_output_has_no_tilt_columns_and_equals_an_explicit_zero_tilt(equinox):
    man = M.lane_change(60, 30.0, period_s=2.0)
    a, b = simulate([Run(equinox, man, Road.uniform(0.9)), Run(equinox, man, Road.uniform(0.9).tilted(0.0, 0.0))])
    assert "bank_rad" not in a.frame.columns
    assert a.frame.equals(b.frame)


def test_at_rest_on_a_bank_the_accelerometer_reads_g_sin_phi(runs):
    f = settled(runs["rest_bank"])
    assert f.ay.mean() == pytest.approx(G * math.sin(PHI), rel=1e-3)
    assert f.ax.abs().max() < 1e-3
    assert np.allclose(f.bank_rad, PHI) and np.allclose(f.grade_rad, 0.0)
    level = settled(runs["rest_level"])
    assert level.ay.abs().max() < 1e-9 and level.vy.abs().max() < 1e-9


def test_at_rest_on_a_bank_and_grade_both_components_are_read(runs):
    f = settled(runs["rest_bank_grade"])
    assert f.ax.mean() == pytest.approx(G * math.sin(THETA), rel=2e-3)
    assert f.ay.mean() == pytest.approx(G * math.sin(PHI) * math.cos(THETA), rel=2e-3)
    gx, gy = road_specific_force(Road.uniform(0.9).tilted(PHI, THETA), [0.0])
    assert (gx[0], gy[0]) == pytest.approx((G * math.sin(THETA), G * math.sin(PHI) * math.cos(THETA)))


def test_at_rest_on_a_bank_the_car_only_creeps_at_the_tires_low_speed_compliance(runs, equinox):
    """Below V_REG the tires are dampers of rate C_alpha / V_REG (models.tire): holding m g sin(phi) takes the
    creep vy = -V_REG m g sin(phi) / sum C_alpha, downhill (to the right), no yaw."""
    f = settled(runs["rest_bank"])
    c_f, c_r = equinox.axle_cornering_stiffness
    creep = -V_REG_MPS * equinox.mass_kg * G * math.sin(PHI) / (c_f + c_r)
    assert f.vy.mean() == pytest.approx(creep, rel=0.05)
    assert f.vy.std() < 0.01 * abs(creep)
    assert f.yaw_rate.abs().max() < 1e-4
    assert abs(runs["rest_bank"].y.iloc[-1]) < 0.05  # m in 10 s


def test_at_constant_speed_on_a_grade_ax_reads_g_sin_theta_and_the_drive_supplies_m_g_sin_theta(runs, equinox):
    up, flat = settled(runs["cruise_grade"]), settled(runs["cruise_level"])
    assert up.vx.mean() == pytest.approx(SPEED_KPH / 3.6, abs=0.01)
    assert up.ax.mean() == pytest.approx(G * math.sin(THETA), rel=1e-2)
    assert flat.ax.abs().mean() < 0.01
    extra_nm = (up.drive_torque - up.brake_torque).mean() - (flat.drive_torque - flat.brake_torque).mean()
    theory_nm = equinox.mass_kg * G * math.sin(THETA) * equinox.wheel_radius_m
    assert extra_nm == pytest.approx(theory_nm, rel=0.05)


def _handling(frame, vehicle, swa_deg):
    """(a_t, delta - L r / u) of a steady turn: the handling curve's point (a_t: the tires' lateral acceleration,
    which the accelerometer's ay is)."""
    u, r, ay = frame.vx.mean(), frame.yaw_rate.mean(), frame.ay.mean()
    return ay, math.radians(swa_deg) / vehicle.steering_ratio - vehicle.wheelbase_m * r / u


def test_steady_turn_on_a_bank_needs_m_g_sin_phi_less_tire_force(runs, equinox):
    """Inside of the turn down by phi: the tires supply m (u r - g sin|phi|) (steady state, vy' = 0), and the yaw
    rate is the one the level road's handling curve delta - L r / u = f(a_t) gives at that tire force (f through
    the two level turns: the tires do not know why they carry the force)."""
    flat, bank = settled(runs["turn_level"]), settled(runs["turn_bank"])
    u, r = bank.vx.mean(), bank.yaw_rate.mean()
    assert bank.ay.mean() == pytest.approx(u * r - G * math.sin(PHI), abs=0.005)
    (a1, f1), (a2, f2) = _handling(flat, equinox, SWA_DEG), _handling(settled(runs["turn_level_small"]), equinox,
                                                                        SWA_SMALL_DEG)
    k = (f1 - f2) / (a1 - a2)  # local understeer gradient
    delta = math.radians(SWA_DEG) / equinox.steering_ratio
    # delta - L r / u = f2 + k (u r - g sin phi - a2), solved for r
    r_theory = (delta - f2 + k * (a2 + G * math.sin(PHI))) / (equinox.wheelbase_m / u + k * u)
    r_flat = flat.yaw_rate.mean()
    assert r > r_flat
    assert r - r_flat == pytest.approx(r_theory - r_flat, rel=0.05)
    tire_force_n = equinox.mass_kg * bank.ay.mean()
    assert tire_force_n == pytest.approx(equinox.mass_kg * (u * r - G * math.sin(PHI)), rel=0.01)


def test_straight_on_a_bank_without_steering_the_car_drifts_downhill(runs, equinox):
    """No steering on a bank (left up): the side force m g sin(phi) at the CG turns an understeering car downhill,
    r = -K g sin(phi) / (L / u + K u) (K the level small turn's understeer); level: straight."""
    f, flat = settled(runs["cruise_bank"]), settled(runs["cruise_level"])
    u = f.vx.mean()
    a, fk = _handling(settled(runs["turn_level_small"]), equinox, SWA_SMALL_DEG)
    k = fk / a
    r_theory = -k * G * math.sin(PHI) / (equinox.wheelbase_m / u + k * u)
    assert f.yaw_rate.mean() == pytest.approx(r_theory, rel=0.15)
    assert runs["cruise_bank"].y.iloc[-1] < -0.5  # m: drifted right (downhill) within 10 s
    assert abs(runs["cruise_level"].y.iloc[-1]) < 1e-6 and flat.yaw_rate.abs().max() < 1e-9


def test_road_refuses_a_tilt_in_degrees():
    with pytest.raises(ValueError, match="bank_rad"):
        Road.uniform(0.9).tilted(bank_rad=3.0)


def test_a_banked_vehicle_does_not_tilt_its_batch_neighbours(runs, equinox):
    """One model holds the batch: the tilt is applied per vehicle, so a level run beside banked ones equals the
    same run alone, and a banked run equals itself alone."""
    alone_level = simulate(Run(equinox, M.straight(SPEED_KPH, 10.0), Road.uniform(0.9))).frame
    alone_bank = simulate(Run(equinox, M.step_steer(SPEED_KPH, SWA_DEG, 10.0),
                              Road.uniform(0.9).tilted(bank_rad=-PHI))).frame
    for batched, alone in ((runs["cruise_level"], alone_level), (runs["turn_bank"], alone_bank)):
        num = [c for c in alone.columns if c != "stop_reason"]
        assert np.allclose(batched[num].to_numpy(float), alone[num].to_numpy(float), rtol=0, atol=1e-9)


def test_a_results_columns_are_its_frame_which_sensor_noise_alone_changes(equinox):
    """``SimResult.columns()`` (what the sweep writes) and ``frame`` are one log: on a tilted road the same
    specific force and tilt columns; sensor noise changes the measured channels and not the truth."""
    from velheal.models.sensors import SensorNoise

    man, road = M.lane_change(60, 30.0, period_s=2.0), Road.uniform(0.9).tilted(bank_rad=PHI, grade_rad=THETA)
    plain, noisy = simulate([Run(equinox, man, road), Run(equinox, man, road, sensor_noise=SensorNoise(), seed=4)])
    cols = plain.columns()
    assert list(plain.frame.columns) == [*cols, "stop_reason"]
    assert not plain.noisy and noisy.noisy
    _, gy = road_specific_force(road, cols["t"])
    assert np.array_equal(cols["ay"], plain.rows[:, list(cols).index("ay")] + gy)
    for res in (plain, noisy):
        assert all(np.array_equal(res.frame[c].to_numpy(), v, equal_nan=True) for c, v in res.columns().items())
    assert np.array_equal(noisy.columns()["vy"], cols["vy"])
    assert not np.array_equal(noisy.columns()["ay"], cols["ay"])
