"""The fused filter: exact answer with known biases and bank, the bicycle correction against eq. 4.4, NaN recovery,
batch equals stream, and the truth columns never read."""

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from velheal.estimator.features import DT_S, G_MPS2, VehicleConstants
from velheal.estimator.fused import FusedEstimator, FusedFilter, FusedNoise
from tools.synthetic import THESIS_VEHICLES

VEHICLE = THESIS_VEHICLES["C-class"]


def kinematic_log(vehicle: VehicleConstants, *, b_ax: float, b_ay_sensor: float, bank_rad: float, b_r: float,
                  duration_s: float = 24.0) -> tuple[pd.DataFrame, float]:
    """A log whose vx, vy follow the filter's discrete kinematics exactly (the truth is recoverable), with constant
    accelerometer and gyro offsets and a road bank read by the accelerometer (its gravity component). Wheels roll
    without slip. Returns the log and the lumped lateral offset the filter must find."""
    n = int(round(duration_s / DT_S))
    t = np.arange(n) * DT_S
    ax = 0.8 * np.sin(2 * np.pi * t / 12.0) + 0.4  # speed swings 10 -> 25 m/s
    r = 0.25 * np.sin(2 * np.pi * 0.3 * t) + 0.05 * np.sin(2 * np.pi * 0.07 * t)
    ay = 3.0 * np.sin(2 * np.pi * 0.3 * t + 0.4)
    vx, vy = np.empty(n), np.empty(n)
    vx[0], vy[0] = 10.0, vehicle.cg_to_rear_m * r[0]
    for k in range(1, n):  # explicit Euler with the sample's own IMU: the filter's prediction
        vx[k] = vx[k - 1] + DT_S * (ax[k] + r[k] * vy[k - 1])
        vy[k] = vy[k - 1] + DT_S * (ay[k] - r[k] * vx[k - 1])
    swa = np.zeros(n)
    half, R = 0.5 * vehicle.track_m, vehicle.wheel_radius_m
    lumped_b_ay = b_ay_sensor + G_MPS2 * math.sin(bank_rad)
    f = pd.DataFrame({
        "t": t, "swa": swa,
        "omega_fl": (vx - r * half) / R, "omega_fr": (vx + r * half) / R,
        "omega_rl": (vx - r * half) / R, "omega_rr": (vx + r * half) / R,
        "ax": ax + b_ax, "ay": ay + lumped_b_ay, "yaw_rate": r + b_r, "vx": vx, "vy": vy,
    })
    return f, lumped_b_ay


def test_filter_recovers_constant_biases_and_bank_then_coasts_on_them():
    f, lumped = kinematic_log(VEHICLE, b_ax=0.12, b_ay_sensor=-0.08, bank_rad=math.radians(3.0), b_r=0.004)
    filt = FusedFilter(VEHICLE, FusedNoise(q_v_mps=1e-4, q_bias_a_mps2_rts=1e-4, q_bias_r_radps_rts=1e-5))
    vy_seen_until = 14.0  # vy pseudo-measurements (the truth, as a perfect kernel) only before this time
    err_after = []
    for row in f.itertuples():
        omega = [row.omega_fl, row.omega_fr, row.omega_rl, row.omega_rr]
        if not filt.started:
            filt.start(omega, 0.0, row.yaw_rate)
            filt.x[1] = row.vy + 0.3  # a wrong start the pseudo-measurements must correct
        else:
            filt.predict(row.ax, row.ay, row.yaw_rate)
        filt.update_wheels(omega, 0.0, row.yaw_rate, row.ax)
        if row.t < vy_seen_until:
            filt.update_vy(row.vy, 0.05)
        else:
            err_after.append(filt.x[1] - row.vy)
    _vx, _vy, b_ax, b_ay, b_r, k_c = filt.x
    assert k_c == 1.0  # no bicycle correction: the stiffness factor is never touched
    assert b_ax == pytest.approx(0.12, abs=0.01)
    assert b_ay == pytest.approx(lumped, abs=0.01)  # sensor offset + g sin(bank), 0.43 m/s^2
    assert b_r == pytest.approx(0.004, abs=2e-4)
    # 10 s with no vy information at all: the integration on the learned offsets stays on the truth
    assert np.max(np.abs(err_after)) < 0.05
    assert abs(filt.x[0] - f["vx"].iloc[-1]) < 0.01


def test_filter_without_bias_states_learned_drifts_away():
    """The same log with the pseudo-measurements but gyro and accelerometer offsets frozen at zero: the coasting
    part drifts by metres per second, so the test above checks the bias states, not an easy log."""
    f, _ = kinematic_log(VEHICLE, b_ax=0.12, b_ay_sensor=-0.08, bank_rad=math.radians(3.0), b_r=0.004)
    filt = FusedFilter(VEHICLE, FusedNoise(q_v_mps=1e-4, q_bias_a_mps2_rts=1e-12, q_bias_r_radps_rts=1e-12,
                                           p0_bias_a_mps2=1e-9, p0_bias_r_radps=1e-9))
    worst = 0.0
    for row in f.itertuples():
        omega = [row.omega_fl, row.omega_fr, row.omega_rl, row.omega_rr]
        if not filt.started:
            filt.start(omega, 0.0, row.yaw_rate)
        else:
            filt.predict(row.ax, row.ay, row.yaw_rate)
        filt.update_wheels(omega, 0.0, row.yaw_rate, row.ax)
        if row.t < 14.0:
            filt.update_vy(row.vy, 0.05)
        else:
            worst = max(worst, abs(filt.x[1] - row.vy))
    assert worst > 1.0


def test_bicycle_correction_is_the_linear_single_track_model():
    """The filter's predicted a_y equals A[0] x + B[0] delta + u r of models.bicycle (eq. 4.4), independently coded."""
    from velheal.healing.reference import vehicle_constants
    from velheal.models.bicycle import state_matrices
    from velheal.models.logio import load_vehicle

    car = load_vehicle("d_class")
    filt = FusedFilter(vehicle_constants(car), FusedNoise(bicycle_form="both"),
                       axle_stiffness_n_per_rad=car.axle_cornering_stiffness)
    rng = np.random.default_rng(3)
    for _ in range(20):
        u, vy, r, delta = rng.uniform(5, 35), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), rng.uniform(-0.05, 0.05)
        filt.x[:] = [u, vy, 0.0, 0.0, 0.0, 1.0]
        A, B = state_matrices(car, u)
        expected = float(A[0] @ np.array([vy, r]) + B[0, 0] * delta + u * r)
        P0 = filt.P.copy()
        filt.noise = FusedNoise(gate_sigmas=1e9, bicycle_form="both")
        # zero innovation leaves the state where it is: feed the model's own a_y
        before = filt.x.copy()
        assert filt.update_bicycle(delta, expected, r)
        np.testing.assert_allclose(filt.x, before, atol=1e-12)
        filt.P = P0


@pytest.mark.parametrize("form", ["rear", "axles"])
def test_axle_corrections_are_the_linear_tires_against_the_newton_euler_forces(form):
    """The per-axle forms: a_y and the yaw acceleration made from the linear tires' forces by m a_y = F_yf + F_yr
    and I_z r' = a F_yf - b F_yr (eq. 4.2, independently coded) give zero innovations: the state stays put; and
    a rear force larger than the tire gives moves vy the way the rear slip says (vy = b r - vx F_yr / C_r)."""
    from velheal.healing.reference import vehicle_constants
    from velheal.models.logio import load_vehicle

    car = load_vehicle("d_class")
    vc = vehicle_constants(car)
    c_f, c_r = car.axle_cornering_stiffness
    a, b, m, iz = car.cg_to_front_m, car.cg_to_rear_m, car.mass_kg, car.yaw_inertia_kgm2
    noise = FusedNoise(gate_sigmas=1e9, bicycle_form=form)
    rng = np.random.default_rng(4)
    for _ in range(20):
        filt = FusedFilter(vc, noise, axle_stiffness_n_per_rad=(c_f, c_r))
        u, vy, r, delta = rng.uniform(5, 35), rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), rng.uniform(-0.05, 0.05)
        f_yf, f_yr = c_f * (delta - (vy + a * r) / u), c_r * (b * r - vy) / u
        ay, r_dot = (f_yf + f_yr) / m, (a * f_yf - b * f_yr) / iz
        filt.x[:] = [u, vy, 0.0, 0.0, 0.0, 1.0]
        assert not filt.update_bicycle(delta, ay, r - r_dot * DT_S)  # no yaw acceleration from one sample
        np.testing.assert_array_equal(filt.x, [u, vy, 0.0, 0.0, 0.0, 1.0])
        assert filt.update_bicycle(delta, ay, r)
        np.testing.assert_allclose(filt.x, [u, vy, 0.0, 0.0, 0.0, 1.0], atol=1e-12)
        filt = FusedFilter(vc, noise, axle_stiffness_n_per_rad=(c_f, c_r))
        filt.x[:] = [u, vy, 0.0, 0.0, 0.0, 1.0]
        filt.update_bicycle(delta, ay, r - r_dot * DT_S)
        filt.P = np.diag([1e-12, 1.0, 1e-12, 1e-12, 1e-12, 1e-12])  # vy uncertain, the rest known
        filt.update_bicycle(delta, ay + 0.5, r)  # more rear force than the tire gives at this vy: its slip,
        assert filt.x[1] < vy  # and so vy, must fall


def test_auto_form_takes_the_rear_axle_on_an_understeering_car_and_both_axles_otherwise():
    """K_us > 0 (the front saturates first): the rear axle's relation; neutral or oversteering: both axles."""
    from velheal.estimator.fused import understeer_gradient

    v = VEHICLE
    a, b, m = v.cg_to_front_m, v.cg_to_rear_m, v.mass_kg
    neutral = (1e5, 1e5 * a / b)  # b / C_f = a / C_r
    assert understeer_gradient(v, neutral) == pytest.approx(0.0, abs=1e-12)
    for c_r_factor, form in ((1.2, "rear"), (1.0, "both"), (0.8, "both")):
        stiffness = (neutral[0], neutral[1] * c_r_factor)
        k_us = understeer_gradient(v, stiffness)
        assert k_us == pytest.approx(m / (a + b) * (b / stiffness[0] - a / stiffness[1]))
        assert FusedFilter(v, FusedNoise(), axle_stiffness_n_per_rad=stiffness).bicycle_form == form
    assert FusedFilter(v, FusedNoise(bicycle_form="axles"), axle_stiffness_n_per_rad=neutral).bicycle_form == "axles"


def test_wheel_rejected_while_it_spins_up():
    """A wheel whose acceleration disagrees with a_x is not used: vx follows the IMU, not the spinning wheel."""
    filt = FusedFilter(VEHICLE, FusedNoise())
    R = VEHICLE.wheel_radius_m
    filt.start([20.0 / R] * 4, 0.0, 0.0)
    for k in range(40):
        filt.predict(0.0, 0.0, 0.0)
        spin = 20.0 + 0.5 * (k + 1)  # the rear-left wheel spins up at 20 m/s^2
        filt.update_wheels([20.0 / R, 20.0 / R, spin / R, 20.0 / R], 0.0, 0.0, 0.0)
    assert filt.x[0] == pytest.approx(20.0, abs=0.02)


@pytest.fixture(scope="module")
def fused(store):
    return FusedEstimator("nw").fit(store)


def _held_out(held_out_logs):
    _name, df, v = held_out_logs[0]
    return df, v


def test_batch_equals_stream(fused, held_out_logs):
    df, v = _held_out(held_out_logs)
    batch = fused.predict(df, v, axle_stiffness_n_per_rad=(9e4, 1e5))
    stream = fused.stream(v, axle_stiffness_n_per_rad=(9e4, 1e5))
    rows = [stream.step(dict(r._asdict())) for r in df.itertuples(index=False)]
    np.testing.assert_array_equal(batch["vy_est"].to_numpy(), np.array([r.vy for r in rows]))
    np.testing.assert_array_equal(batch["vx_est"].to_numpy(), np.array([r.vx for r in rows]))
    np.testing.assert_array_equal(batch["upper"].to_numpy(), np.array([r.vy_upper for r in rows]))


def test_truth_columns_are_never_read(fused, held_out_logs):
    df, v = _held_out(held_out_logs)
    a = fused.predict(df, v, axle_stiffness_n_per_rad=(9e4, 1e5))
    changed = df.assign(vy=df["vy"] * -3.0 + 1.0, vx=df["vx"] + 7.0)
    b = fused.predict(changed, v, axle_stiffness_n_per_rad=(9e4, 1e5))
    pd.testing.assert_frame_equal(a, b)
    c = fused.predict(df.drop(columns=["vx", "vy"]), v, axle_stiffness_n_per_rad=(9e4, 1e5))
    pd.testing.assert_frame_equal(a, c)


def test_nan_samples_are_flagged_predicted_through_and_recovered(fused, held_out_logs):
    df, v = _held_out(held_out_logs)
    clean = fused.predict(df, v, axle_stiffness_n_per_rad=(9e4, 1e5))
    broken = df.copy()
    gap = slice(60, 66)
    broken.loc[broken.index[gap], "ay"] = np.nan
    broken.loc[broken.index[62], "omega_fl"] = np.inf
    out = fused.predict(broken, v, axle_stiffness_n_per_rad=(9e4, 1e5))
    assert not out["valid"].iloc[gap].any()
    assert out["valid"].drop(out.index[gap]).all()
    assert np.isfinite(out["estimate"].iloc[gap]).all()  # predicted through, not held at NaN
    width = (out["upper"] - out["lower"]).to_numpy()
    assert width[65] > width[59]  # uncertainty grows while coasting
    assert abs(out["estimate"].iloc[-1] - clean["estimate"].iloc[-1]) < 0.02
    assert abs(out["vx_est"].iloc[-1] - clean["vx_est"].iloc[-1]) < 0.01


def test_fused_vy_beats_kernel_alone_on_held_out_vehicle(fused, held_out_logs, store):
    """On the held-out vehicle's bicycle-model logs, the fused vy is at least as good as the NW kernel it uses."""
    from velheal.estimator import KernelEstimator

    nw = KernelEstimator("vy", "nw").fit(store)
    for _name, df, v in held_out_logs:
        m, L = v.mass_kg, v.cg_to_front_m + v.cg_to_rear_m
        c = (10.0 * m * G_MPS2 * v.cg_to_rear_m / L, 11.5 * m * G_MPS2 * v.cg_to_front_m / L)  # synthetic's tires
        f = fused.predict(df, v, axle_stiffness_n_per_rad=c)
        k = nw.predict(df, v)
        e_f = np.sqrt(np.mean((f["estimate"] - df["vy"]) ** 2))
        e_k = np.sqrt(np.mean((k["estimate"] - df["vy"]) ** 2))
        assert e_f <= e_k * 1.05
        covered = ((f["lower"] <= df["vy"]) & (df["vy"] <= f["upper"])).mean()
        assert covered > 0.8


def test_a_wrong_state_does_not_lock_out_the_bicycle_correction():
    """Straight running with vy wrong by 1 m/s and a confident covariance: the gate refuses the bicycle correction
    at first, but a run of refusals lets it through and vy comes back (it stayed wrong before the gate reset)."""
    filt = FusedFilter(VEHICLE, FusedNoise(), axle_stiffness_n_per_rad=(9e4, 1e5))
    R = VEHICLE.wheel_radius_m
    filt.start([20.0 / R] * 4, 0.0, 0.0)
    filt.x[1] = 1.0
    filt.P[1, 1] = 1e-6
    for _ in range(80):  # 2 s
        filt.predict(0.0, 0.0, 0.0)
        filt.update_wheels([20.0 / R] * 4, 0.0, 0.0, 0.0)
        filt.update_bicycle(0.0, 0.0, 0.0)
    assert filt.rejected >= FusedNoise().gate_reset_steps
    assert abs(filt.x[1]) < 0.05


def test_stiffness_factor_recovers_a_planted_tire_stiffness(wheels_and_bicycle):
    """A car whose tires are 1.3x stiffer than the filter's model (linear range, exact single-track log): with the
    stiffness factor free the filter finds 1.3 and vy, with it fixed the model's error stays in vy."""
    from tools.synthetic import simulate, steering

    v = VEHICLE
    swa = steering("sine", 20.0, 0.8, 0.4)
    df = simulate(v, swa, 20.0, mu=5.0)  # mu high: the tires stay linear
    L = v.cg_to_front_m + v.cg_to_rear_m
    planted = (10.0 * v.mass_kg * G_MPS2 * v.cg_to_rear_m / L, 11.5 * v.mass_kg * G_MPS2 * v.cg_to_front_m / L)
    model = (planted[0] / 1.3, planted[1] / 1.3)
    free = FusedNoise(p0_stiffness=0.5, q_stiffness_rts=0.001)
    fixed = FusedNoise(p0_stiffness=0.0, q_stiffness_rts=0.0)
    x_free, x_fixed = (wheels_and_bicycle(FusedFilter(v, noise, axle_stiffness_n_per_rad=model), df, v.steering_ratio)
                       for noise in (free, fixed))
    (vy_free, kc), (vy_fixed, kc_fixed) = (x_free[:, 1], x_free[:, 5]), (x_fixed[:, 1], x_fixed[:, 5])
    assert kc[-1] == pytest.approx(1.3, abs=0.05)
    assert np.all(kc_fixed == 1.0)
    late = df["t"].to_numpy() > 10.0
    err_free = np.sqrt(np.mean((vy_free[late] - df["vy"].to_numpy()[late]) ** 2))
    err_fixed = np.sqrt(np.mean((vy_fixed[late] - df["vy"].to_numpy()[late]) ** 2))
    assert err_free < 0.5 * err_fixed


def test_kernel_sigma_grows_with_the_distance_to_the_store(fused, held_out_logs):
    """NW's confidence: a query on a store row gets the floor, one far from every row a larger standard deviation."""
    from velheal.estimator.core import StepResult

    _df, v = _held_out(held_out_logs)
    noise = FusedNoise(kernel_floor_mps=0.015, kernel_count_mps=0.0, kernel_distance_mps=0.01,
                       kernel_distance_power=2.0, kernel_spread_gain=0.0, kernel_extrapolation_factor=2.0,
                       kernel_confidence_every=1)
    est = FusedEstimator("nw", noise=noise)
    est.kernel_, est._fitted = fused.kernel_, True
    stream = est.stream(v, axle_stiffness_n_per_rad=(9e4, 1e5))
    k = StepResult(0.0, 0.1, math.nan, math.nan, 0, 20, True, False)
    X = fused.kernel_.selector_.Z[len(fused.kernel_.selector_.Z) // 2] / fused.kernel_.selector_.scale \
        + fused.kernel_.selector_.lo
    stream.kernel.last_features = X
    near = stream.kernel_sigma(k)
    stream.kernel.last_features = X + 5.0 * (fused.kernel_.hi_ - fused.kernel_.lo_)
    far = stream.kernel_sigma(k)
    assert near < 0.05
    assert far > 10 * near
    assert stream.kernel_sigma(k._replace(extrapolating=True)) == pytest.approx(
        far * est.noise.kernel_extrapolation_factor)


def test_interval_disagreement_widens_vy_only_and_leaves_the_estimates(fused, held_out_logs):
    """The disagreement term of the interval: estimates and vx bounds unchanged, vy bounds wider where the kernel
    and the filter disagree (and never narrower)."""
    df, v = _held_out(held_out_logs)
    outs = []
    for k_d in (0.0, 2.0):
        est = FusedEstimator("nw", noise=FusedNoise(interval_disagreement=k_d))
        est.kernel_, est._fitted = fused.kernel_, True
        outs.append(est.predict(df, v, axle_stiffness_n_per_rad=(9e4, 1e5)))
    a, b = outs
    np.testing.assert_array_equal(a["vy_est"].to_numpy(), b["vy_est"].to_numpy())
    np.testing.assert_array_equal(a["vx_upper"].to_numpy(), b["vx_upper"].to_numpy())
    wa, wb = (a["vy_upper"] - a["vy_lower"]).to_numpy(), (b["vy_upper"] - b["vy_lower"]).to_numpy()
    assert np.all(wb >= wa - 1e-12)
    gap = np.abs(a["kernel_vy"] - a["vy_est"]).to_numpy()
    assert np.nanmax(wb - wa) > 0.0 and np.nanmax(gap) > 0.0


def test_a_kernel_that_keeps_disagreeing_with_the_physics_is_trusted_less(ref_logs, held_out_logs):
    """A store whose vy is off by 0.3 m/s everywhere: with the disagreement gain the filter leans on its physics
    and keeps its error well below the wrong kernel's pull; on the right store the gain changes little."""
    from dataclasses import replace

    from velheal.estimator import ReferenceStore

    wrong = ReferenceStore.build([d.assign(vy=d["vy"] + 0.3) for _, d, _ in ref_logs], [v for _, _, v in ref_logs],
                                 tests=[n for n, _, _ in ref_logs])
    right = ReferenceStore.build([d for _, d, _ in ref_logs], [v for _, _, v in ref_logs],
                                 tests=[n for n, _, _ in ref_logs])
    _name, df, v = held_out_logs[0]
    m, L = v.mass_kg, v.cg_to_front_m + v.cg_to_rear_m
    c = (10.0 * m * G_MPS2 * v.cg_to_rear_m / L, 11.5 * m * G_MPS2 * v.cg_to_front_m / L)  # synthetic's tires

    def rmse(store, gain):
        est = FusedEstimator("nw", noise=replace(FusedNoise(), kernel_disagreement_gain=gain)).fit(store)
        return float(np.sqrt(np.mean((est.predict(df, v, axle_stiffness_n_per_rad=c)["estimate"] - df["vy"]) ** 2)))

    assert rmse(wrong, 8.0) < 0.5 * rmse(wrong, 0.0)
    assert rmse(right, 8.0) < rmse(right, 0.0) + 0.01


def test_the_second_model_is_silent_where_the_bicycle_holds_and_takes_over_where_it_does_not(store, held_out_logs):
    """Both-axle bicycle correction, the held-out car's true stiffnesses: on its clean logs the bicycle
    innovations match their stated noise, the second model keeps a weight near 0 and the estimate is the single
    filter's; with 0.6 m/s^2 of white noise on a_y (a real car's accelerometer, ten times what the bicycle's
    sigma at small a_y states) the second model takes over and the error falls below 0.8 x the single filter's."""
    both = replace(FusedNoise(), bicycle_form="both")
    two = FusedEstimator("nw", noise=both).fit(store)
    one = FusedEstimator("nw", noise=replace(both, model_check_tau_s=0.0)).fit(store)
    for _name, clean, v in held_out_logs:
        m, L = v.mass_kg, v.cg_to_front_m + v.cg_to_rear_m
        c = (10.0 * m * G_MPS2 * v.cg_to_rear_m / L, 11.5 * m * G_MPS2 * v.cg_to_front_m / L)  # synthetic's tires
        noisy = clean.assign(ay=clean["ay"] + np.random.default_rng(1).normal(0.0, 0.6, len(clean)))
        for df, weight_ok, error_ok in ((clean, lambda w: w < 0.05, lambda a, b: a <= 1.01 * b),
                                        (noisy, lambda w: w > 0.9, lambda a, b: a < 0.8 * b)):
            stream = two.stream(v, axle_stiffness_n_per_rad=c)
            weights, est = [], []
            for row in df.itertuples(index=False):
                est.append(stream.step(dict(row._asdict())).vy)
                weights.append(stream.alt_weight)
            e_two = np.sqrt(np.mean((np.array(est) - df["vy"]) ** 2))
            e_one = np.sqrt(np.mean((one.predict(df, v, axle_stiffness_n_per_rad=c)["estimate"] - df["vy"]) ** 2))
            assert weight_ok(np.mean(weights)) and error_ok(e_two, e_one), (np.mean(weights), e_two, e_one)
            column = two.predict(df, v, axle_stiffness_n_per_rad=c)["model_weight"].to_numpy()
            np.testing.assert_array_equal(column, weights)  # the estimate file says which model it rests on
