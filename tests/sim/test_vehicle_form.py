"""The car's form in the simulator against theory: roll axis, reference point, steering lag, tire shape and load
sensitivity (the ``[simulator]`` keys of issue 10)."""

import math

import mujoco
import numpy as np
import pytest

from velheal.models.logio import load_vehicle
from velheal.models.tire import fiala_lateral, load_sensitive_mu
from velheal.models.vehicle import cornering_stiffness
from velheal.sim import maneuvers as M
from velheal.sim.model import build, unloaded_radius_m
from velheal.sim.simulator import Road, Run, simulate


@pytest.fixture(scope="module")
def equinox():
    return load_vehicle("chevrolet_equinox")


def _roll_probe(vehicle, dt=5e-4, t_end=3.0, freq_hz=1.5, torque_nm=1500.0, c_hold=1e5):
    """Roll the model's body by a sinusoidal torque while the contact patches are held (standstill tires).

    An independent harness: the compiled model of ``sim.model`` with its own force laws (radial tire spring,
    a stiff horizontal damper at each contact patch, the roll torque on the chassis), stepped by plain
    ``mj_step``. Returns the least-squares slope of the CG's lateral velocity on the roll rate p (m).
    """
    model, data, lay = build([vehicle], dt)
    r0 = unloaded_radius_m(vehicle)
    k_t, c_t = vehicle.tire_vertical_stiffness_n_per_m, vehicle.tire_vertical_damping_ns_per_m
    cb, fd = int(lay.chassis_body[0]), int(lay.free_dof[0])
    jacp = np.zeros((3, model.nv))
    vy, p = [], []
    for step in range(int(t_end / dt)):
        t = step * dt
        mujoco.mj_forward(model, data)
        data.qfrc_applied[:] = 0.0
        for c in range(4):
            carrier = int(lay.carrier_body[0, c])
            centre = data.xpos[int(lay.wheel_body[0, c])]
            patch = np.array([centre[0], centre[1], 0.0])
            mujoco.mj_jac(model, data, jacp, None, patch, carrier)
            vel = jacp @ data.qvel
            fz = max(k_t * (r0[c // 2] - centre[2]) - c_t * vel[2], 0.0)
            mujoco.mj_applyFT(model, data, np.array([-c_hold * vel[0], -c_hold * vel[1], fz]), np.zeros(3),
                              patch, carrier, data.qfrc_applied)
        rot = data.xmat[cb].reshape(3, 3)
        roll_torque = rot[:, 0] * torque_nm * math.sin(2 * math.pi * freq_hz * t)
        mujoco.mj_applyFT(model, data, np.zeros(3), roll_torque, data.xpos[cb], cb, data.qfrc_applied)
        if t > 1.0:
            vy.append(data.qvel[fd + 1])
            p.append((rot @ data.qvel[fd + 3:fd + 6])[0])
        mujoco.mj_step(model, data)
    vy, p = np.array(vy), np.array(p)
    assert np.abs(p).max() > 0.05  # the body did roll
    return float(vy @ p / (p @ p))


# columns: front and rear roll-centre height (m)
ROLL_CENTRES = [(0.0, 0.0), (0.15, 0.15), (0.3, 0.3), (-0.1, -0.1), (0.05, 0.3)]


@pytest.mark.parametrize("h_front,h_rear", ROLL_CENTRES)
def test_roll_rate_enters_the_cg_lateral_velocity_by_the_roll_axis_geometry(equinox, h_front, h_rear):
    """x forward, y left, z up: a body rolling at p (left side up for p > 0) about an axis at height h_ra
    moves its CG, h - h_ra above the axis, sideways at vy = -(h - h_ra) p. Tires made radially stiff so that
    the body rolls on its suspension only; within 1.5 cm."""
    v = equinox.replace(roll_centre_height_front_m=h_front, roll_centre_height_rear_m=h_rear,
                        tire_vertical_stiffness_n_per_m=5e6)
    h_ra = (v.cg_to_rear_m * h_front + v.cg_to_front_m * h_rear) / v.wheelbase_m
    assert _roll_probe(v) == pytest.approx(-(v.cg_height_m - h_ra), abs=0.015)


def _axle_load_transfer(v, ay):
    """Steady lateral load transfer per axle (N, one wheel's change): geometric through the roll centre,
    elastic through the axle's roll stiffness, and the unsprung masses' own (Milliken 18.4)."""
    m_u, m_s, h, r_e = v.unsprung_mass_kg, v.sprung_mass_kg, v.cg_height_m, v.wheel_radius_m
    T, L, a, b = v.track_m, v.wheelbase_m, v.cg_to_front_m, v.cg_to_rear_m
    b_s = b - m_u * (2 * a - 2 * b) / m_s  # sprung CoM to the rear axle
    h_s = h - 4 * m_u * (r_e - h) / m_s  # sprung CoM height
    (k_f, k_r), (bar_f, bar_r) = v.suspension_stiffness_n_per_m, v.anti_roll_stiffness_n_per_m
    roll_f, roll_r = (k_f / 2 + bar_f) * T ** 2, (k_r / 2 + bar_r) * T ** 2
    h_f, h_r = v.roll_centre_height_front_m, v.roll_centre_height_rear_m
    arm = h_s - (h_f * b_s + h_r * (L - b_s)) / L
    phi = m_s * arm * ay / (roll_f + roll_r - m_s * 9.81 * arm)
    front = (m_s * ay * b_s / L * h_f + roll_f * phi + 2 * m_u * ay * r_e) / T
    rear = (m_s * ay * (L - b_s) / L * h_r + roll_r * phi + 2 * m_u * ay * r_e) / T
    return front, rear


@pytest.mark.parametrize("h_front,h_rear", [(0.0, 0.0), (0.3, 0.05), (0.05, 0.3)])
def test_lateral_force_reaches_the_body_at_the_roll_centres(equinox, h_front, h_rear):
    """Per-axle load transfer in a steady turn follows the roll-centre formula within 6 %."""
    v = equinox.replace(roll_centre_height_front_m=h_front, roll_centre_height_rear_m=h_rear)
    ss = simulate(Run(v, M.step_steer(60, 40, 5.0), Road.uniform(0.9))).frame.query("t > 3.5")
    fz = ss[["fz_fl", "fz_fr", "fz_rl", "fz_rr"]].to_numpy()
    front, rear = _axle_load_transfer(v, ss.ay.mean())
    assert (fz[:, 1] - fz[:, 0]).mean() / 2 == pytest.approx(front, rel=0.06)
    assert (fz[:, 3] - fz[:, 2]).mean() / 2 == pytest.approx(rear, rel=0.06)


def test_raising_the_front_roll_centre_moves_load_transfer_to_the_front(equinox):
    def front_share(v):
        ss = simulate(Run(v, M.step_steer(60, 40, 5.0), Road.uniform(0.9))).frame.query("t > 3.5")
        d = ss[["fz_fr", "fz_fl", "fz_rr", "fz_rl"]].mean().to_numpy()
        return (d[0] - d[1]) / (d[0] - d[1] + d[2] - d[3])

    assert front_share(equinox.replace(roll_centre_height_front_m=0.25)) > front_share(equinox) + 0.03


@pytest.mark.parametrize("reference_point", ["cg", "sprung_cg"])
def test_the_accelerometer_reads_the_reference_points_acceleration(equinox, reference_point):
    """ax = u' - v psi', ay = v' + u psi' of the recorded (u, v) at the reference point: within 0.05 m/s^2
    RMS (numerical differentiation of 40 Hz samples) on a lane change of 6 m/s^2."""
    f = simulate(Run(equinox.replace(reference_point=reference_point), M.lane_change(80, 60.0),
                     Road.uniform(0.9))).frame
    t, u, w = f.t.to_numpy(), f.vx.to_numpy(), f.vy.to_numpy()
    psi_rate = np.gradient(np.unwrap(f.psi.to_numpy()), t)
    inner = slice(2, -2)
    assert f.ay.abs().max() > 5.0
    ay_err = (np.gradient(w, t) + u * psi_rate - f.ay.to_numpy())[inner]
    ax_err = (np.gradient(u, t) - w * psi_rate - f.ax.to_numpy())[inner]
    assert np.sqrt(np.mean(ay_err ** 2)) < 0.05 and np.sqrt(np.mean(ax_err ** 2)) < 0.05


def test_the_sprung_mass_reference_point_is_the_sprung_cg_of_the_same_motion(equinox):
    """vy at the sprung CoM = vy at the whole car's CG + x_s r - z_s p (rigid body; x_s, z_s its offsets)."""
    runs = [Run(equinox.replace(reference_point=ref), M.lane_change(80, 60.0), Road.uniform(0.9))
            for ref in ("cg", "sprung_cg")]
    cg, sprung = (r.frame for r in simulate(runs))
    m_u, m_s = equinox.unsprung_mass_kg, equinox.sprung_mass_kg
    x_s = -sum(m_u * x for x, _ in equinox.corner_positions_m) / m_s
    z_s = -4 * m_u * (equinox.wheel_radius_m - equinox.cg_height_m) / m_s
    p = np.gradient(sprung.roll.to_numpy(), sprung.t.to_numpy())
    predicted = cg.vy.to_numpy() + x_s * cg.yaw_rate.to_numpy() - z_s * p
    difference = np.sqrt(np.mean((sprung.vy.to_numpy() - cg.vy.to_numpy()) ** 2))
    assert difference > 1e-3  # the two points do differ
    assert np.sqrt(np.mean((sprung.vy.to_numpy() - predicted) ** 2)) < 0.05 * difference


@pytest.mark.parametrize("lag_s", [0.0, 0.002, 0.02])
def test_road_wheels_trail_a_steering_ramp_by_the_set_lag(equinox, lag_s):
    v = equinox.replace(steer_lag_s=lag_s)
    f = simulate(Run(v, M.ramp_steer(60, 20.0, 3.0), Road.uniform(0.9))).frame.query("t > 1.5")
    rate = math.radians(20.0) / v.steering_ratio
    measured = (f.swa / v.steering_ratio - f.delta) / rate
    np.testing.assert_allclose(measured, lag_s, atol=1e-6)


def test_the_default_steering_lag_is_under_5_ms_and_delays_the_yaw_response_by_itself(equinox):
    """A lag tau much shorter than the maneuver acts on the car as a delay: r(t; tau) = r(t - tau; 0)."""
    assert equinox.steer_lag_s < 0.005
    man = M.sine_steer(80, 40.0, 0.5, cycles=2)
    base, slow = (simulate(Run(equinox.replace(steer_lag_s=lag), man, Road.uniform(0.9))).frame
                  for lag in (0.0, 0.03))
    t = base.t.to_numpy()
    delayed = np.interp(t - 0.03, t, base.yaw_rate.to_numpy())
    change = np.sqrt(np.mean((slow.yaw_rate - base.yaw_rate) ** 2))
    assert change > 1e-3
    assert np.sqrt(np.mean((slow.yaw_rate.to_numpy() - delayed) ** 2)) < 0.1 * change


@pytest.mark.parametrize("shape", [1.5, 2.0, 3.0])
def test_tire_forces_in_the_loop_follow_the_brush_curve_of_the_set_shape(equinox, shape):
    """Steady turn at 5 m/s^2: each tire's F_y is the numpy brush curve at its own slip angle and load, with
    C_alpha on Pacejka's load curve, within 1 % (the small drive slip takes the rest)."""
    v = equinox.replace(fiala_shape=shape)
    ss = simulate(Run(v, M.step_steer(60, 60, 5.0), Road.uniform(0.9))).frame.query("t > 3.5")
    assert ss.ay.mean() > 5.0
    for c, static, c_alpha in (("fl", v.static_wheel_load_n[0], v.c_alpha_front_n_per_rad),
                               ("rr", v.static_wheel_load_n[1], v.c_alpha_rear_n_per_rad)):
        fz = ss[f"fz_{c}"].to_numpy()
        c_a = c_alpha * cornering_stiffness(fz, v.tire_nominal_load_n) / cornering_stiffness(
            static, v.tire_nominal_load_n)
        expected = fiala_lateral(ss[f"alpha_{c}"].to_numpy(), fz, 0.9, c_a, shape)
        np.testing.assert_allclose(ss[f"fy_{c}"].to_numpy(), expected, rtol=0.01)


def test_a_lower_shape_gives_more_lateral_acceleration_at_the_same_steering(equinox):
    ay = [simulate(Run(equinox.replace(fiala_shape=n), M.step_steer(60, 80, 5.0), Road.uniform(0.9)))
          .frame.query("t > 3.5").ay.mean() for n in (2.0, 3.0)]
    assert ay[0] > ay[1]


def test_a_sliding_tire_gives_its_load_sensitive_friction(equinox):
    """On a ramp steer to the limit every sliding tire's |F| = mu (1 - k (F_z / F_z,static - 1)) F_z within
    1e-9, and the car reaches less lateral acceleration than with load-independent friction."""
    runs = [Run(equinox.replace(friction_load_sensitivity=k), M.ramp_steer(60, 10.0, 25.0), Road.uniform(0.9))
            for k in (0.0, 0.3)]
    plain, sensitive = (r.frame for r in simulate(runs))
    v = runs[1].vehicle
    checked = 0
    for c, static, c_alpha in (("fl", v.static_wheel_load_n[0], v.c_alpha_front_n_per_rad),
                               ("rl", v.static_wheel_load_n[1], v.c_alpha_rear_n_per_rad)):
        f = sensitive
        mu_tire = load_sensitive_mu(0.9, f[f"fz_{c}"], static, 0.3)
        c_a = c_alpha * cornering_stiffness(f[f"fz_{c}"], v.tire_nominal_load_n) / cornering_stiffness(
            static, v.tire_nominal_load_n)
        slip_x = v.c_kappa_n * f[f"fz_{c}"] / v.tire_nominal_load_n * f[f"kappa_{c}"]
        sliding = np.hypot(slip_x, c_a * np.tan(f[f"alpha_{c}"])) > 3.0 * mu_tire * f[f"fz_{c}"] * 1.01
        force = np.hypot(f[f"fx_{c}"], f[f"fy_{c}"])
        np.testing.assert_allclose(force[sliding], (mu_tire * f[f"fz_{c}"])[sliding], rtol=1e-9)
        checked += int(sliding.sum())
    assert checked > 50
    assert sensitive.ay.abs().max() < 0.97 * plain.ay.abs().max()


def _steady_turn(vehicle, front, rear, swa_deg=30.0, speed_kph=60.0):
    """Steady state of a step steer with roll steer (front, rear): means of yaw rate, vy, roll, vx after 4 s."""
    v = vehicle.replace(roll_steer_front=front, roll_steer_rear=rear)
    ss = simulate(Run(v, M.step_steer(speed_kph, swa_deg, 6.0), Road.uniform(0.9))).frame.query("t > 4.5")
    return ss.yaw_rate.mean(), ss.vy.mean(), ss.roll.mean(), ss.vx.mean(), ss.delta.mean()


def test_roll_steer_acts_on_the_steady_yaw_rate_through_the_steer_difference_of_the_axles(equinox):
    """Linear bicycle model: the steady yaw rate depends on delta_f - delta_r only, and roll steer eps turns an
    axle by -eps phi (toward the roll for eps > 0). So a front roll understeer of e and a rear roll steer of -e
    give the same yaw rate (within 0.5 %), and the yaw rate falls to (delta - e phi) / delta of the plain car's
    (within 3 %: the tires' small non-linearity at 2.5 m/s^2)."""
    e = 0.1
    r0, _, _, _, delta = _steady_turn(equinox, 0.0, 0.0)
    r_front, _, phi_front, _, _ = _steady_turn(equinox, e, 0.0)
    r_rear, _, _, _, _ = _steady_turn(equinox, 0.0, -e)
    assert phi_front > 0.01  # a left turn rolls the body to the right (ISO roll > 0)
    assert r_front == pytest.approx(r_rear, rel=0.005)
    assert r_front == pytest.approx(r0 * (delta - e * phi_front) / delta, rel=0.03)
    assert r_front < r0


def test_rear_roll_steer_adds_its_steer_angle_times_speed_to_the_lateral_velocity(equinox):
    """With the same yaw rate and axle forces, the rear slip angle is the same, so steering the rear wheels by
    delta_r = e phi (eps_r = -e) moves the CG's lateral velocity by u delta_r (v = b r - u alpha_r + u delta_r),
    against the run with the same steer difference put on the front axle; within 10 %."""
    e = 0.1
    _, vy_front, phi_a, _, _ = _steady_turn(equinox, e, 0.0)
    _, vy_rear, phi_b, u, _ = _steady_turn(equinox, 0.0, -e)
    expected = u * e * 0.5 * (phi_a + phi_b)
    assert expected > 0.03
    assert vy_rear - vy_front == pytest.approx(expected, rel=0.1)


@pytest.mark.parametrize("coupling", [0.0, 0.5, 1.0])
def test_tire_forces_in_the_loop_follow_the_combined_curve_of_the_set_coupling(equinox, coupling):
    """Braking at 2 m/s^2 through a turn (a_y 1-2.5 m/s^2) on mu 0.9: each tire's F_x, F_y are the numpy
    combined brush forces at its own slips and load with the set coupling, within 1e-6 of the friction
    limit; and a braked front tire's F_y differs from the isotropic combination's at the same slips by more
    than 2 % for coupling 0 (what the key changes)."""
    from velheal.models.tire import fiala_combined

    t = np.arange(0.0, 8.0, 0.005)
    swa = np.radians(25.0) * np.clip((t - 1.0) / 0.5, 0.0, 1.0)
    vx = np.where(t < 4.0, 60 / 3.6, 60 / 3.6 - 2.0 * (t - 4.0))
    v = equinox.replace(combined_slip_coupling=coupling)
    f = simulate(Run(v, M.replay(t, swa, vx), Road.uniform(0.9))).frame.query("t > 5.0 and t < 7.0")
    assert f.ax.mean() < -1.5 and f.ay.abs().mean() > 1.0
    static = v.static_wheel_load_n[0]
    fz = f.fz_fl.to_numpy()
    c_a = v.c_alpha_front_n_per_rad * cornering_stiffness(fz, v.tire_nominal_load_n) / cornering_stiffness(
        static, v.tire_nominal_load_n)
    c_k = v.c_kappa_n * fz / v.tire_nominal_load_n
    args = (f.kappa_fl.to_numpy(), f.alpha_fl.to_numpy(), fz, 0.9, c_k, c_a, v.fiala_shape)
    fx, fy = fiala_combined(*args, coupling)
    np.testing.assert_allclose(f.fx_fl, fx, rtol=0, atol=1e-6 * 0.9 * fz.max())
    np.testing.assert_allclose(f.fy_fl, fy, rtol=0, atol=1e-6 * 0.9 * fz.max())
    if coupling == 0.0:
        assert np.median(np.abs(fy) / np.abs(fiala_combined(*args, 1.0)[1])) > 1.02
