"""Calibration recovers parameters planted in the project's own simulator, from noisy measured channels only."""

import math

import numpy as np
import pandas as pd
import pytest

from velheal.models.logio import LoggedTest, load_vehicle
from velheal.models.sensors import SensorNoise
from velheal.models.vehicle import G
from velheal.sim import calibrate as C
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, simulate


def _subset(*keys):
    return tuple(c for c in C.CANDIDATES if c.key in keys)


def _logged(vehicle, man, mu, prior_mu, seed=3):
    res = simulate(Run(vehicle, man, Road.uniform(mu), sensor_noise=SensorNoise(), seed=seed))
    assert res.status == "ok"
    return LoggedTest(res.frame, vehicle, {"mu": prior_mu}, {}, None)


@pytest.fixture(scope="module")
def prior():
    return load_vehicle("d_class")


def test_friction_lower_bound_is_the_peak_use_of_the_friction_circle_and_never_above_it():
    t = np.arange(400) * 0.025
    rng = np.random.default_rng(0)
    ay = 0.5 * G * np.clip(np.sin(2 * np.pi * 0.2 * t) * 1.5, -1, 1) + rng.normal(0, 0.3, t.size)
    ax = 0.1 * G * np.ones_like(t)
    frame = pd.DataFrame({"t": t, "ax": ax, "ay": ay})
    lb = C.friction_lower_bound(frame)
    true_peak = math.hypot(0.5, 0.1)
    assert true_peak - 0.04 < lb <= true_peak
    assert lb < C.friction_peak_use(frame) < true_peak + 0.04  # the estimate (noise lifts it a little)
    # noise alone does not prove grip: a car standing still with a noisy accelerometer proves almost nothing
    still = pd.DataFrame({"t": t, "ax": rng.normal(0, 0.3, t.size), "ay": rng.normal(0, 0.3, t.size)})
    assert C.friction_lower_bound(still) < 0.02


@pytest.fixture(scope="module")
def powerful_log(prior):
    """A noisy hard acceleration to 120 kph and braking of a d_class with 2.5x the preset's power: the preset
    cannot follow its speed."""
    true = prior.replace(power_to_mass_w_per_kg=2.5 * prior.power_to_mass_w_per_kg, max_drive_accel_g=0.9)
    return _logged(true, M.accel_brake(30, 120, 5.0, 7.0), 0.9, 0.9), true


def test_longitudinal_bounds_never_claim_more_than_the_car_has_and_exceed_a_weak_prior(prior, powerful_log):
    log, true = powerful_log
    frame = C.used_frame(log)
    bounds = C.longitudinal_lower_bounds(frame, true)
    h = C.LONGITUDINAL_HEADROOM
    assert bounds["power_to_mass_w_per_kg"] / h <= true.power_to_mass_w_per_kg
    assert bounds["max_drive_accel_g"] / h <= true.max_drive_accel_g
    assert bounds["max_brake_decel_g"] / h <= true.max_brake_decel_g
    assert bounds["power_to_mass_w_per_kg"] > 1.3 * prior.power_to_mass_w_per_kg  # the preset cannot follow
    # the braking the log asked for (7 m/s^2) is what it proves, within the accelerometer's noise
    assert 0.9 * 7.0 / G < bounds["max_brake_decel_g"] / h < 1.15 * 7.0 / G
    # a log that only cruises proves little
    cruise = C.longitudinal_lower_bounds(C.used_frame(_logged(prior, M.straight(60, 4.0), 0.9, 0.9)), prior)
    assert cruise["power_to_mass_w_per_kg"] < 0.5 * prior.power_to_mass_w_per_kg


def test_a_prior_too_weak_for_the_log_is_raised_to_what_it_needs_and_then_follows_it(prior, powerful_log):
    log, true = powerful_log
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad", "power_to_mass_w_per_kg"),
                      max_nfev=3)
    power = next(p for p in cal.parameters if p.key == "power_to_mass_w_per_kg")
    assert power.lower_bound > 1.3 * prior.power_to_mass_w_per_kg
    assert cal.vehicle.power_to_mass_w_per_kg >= power.lower_bound - 1e-6
    assert any("power_to_mass_w_per_kg" in n and "raised" in n for n in cal.notes)
    assert cal.residuals_after["omega_rl"] < 0.5 * cal.residuals_before["omega_rl"]  # it now keeps up


def test_channel_noise_finds_white_noise_on_a_smooth_signal():
    t = np.arange(800) * 0.025
    rng = np.random.default_rng(1)
    frame = pd.DataFrame({c: 3.0 * np.sin(2 * np.pi * 0.3 * t) for c in C.RESIDUAL_CHANNELS})
    frame["ay"] = frame["ay"] + rng.normal(0, 0.5, t.size)
    noise = C.channel_noise(frame)
    assert noise["ay"] == pytest.approx(math.hypot(0.5, C.NOISE_FLOOR["ay"]), rel=0.1)
    assert noise["ax"] == pytest.approx(C.NOISE_FLOOR["ax"], rel=0.05)  # smooth: only the floor


def test_planted_stiffness_and_inertia_are_recovered_from_a_noisy_sine_steer(prior):
    true = prior.replace(c_alpha_front_n_per_rad=1.15 * prior.c_alpha_front_n_per_rad,
                         c_alpha_rear_n_per_rad=0.9 * prior.c_alpha_rear_n_per_rad,
                         yaw_inertia_kgm2=1.12 * prior.yaw_inertia_kgm2)
    log = _logged(true, M.sine_steer(80, 60.0, 0.8, cycles=4), 0.9, 0.9)
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad",
                                                       "yaw_inertia_kgm2"), hold=())
    got = {p.key: p for p in cal.parameters}
    assert all(p.identifiable for p in got.values())
    for key, tol in (("c_alpha_front_n_per_rad", 0.05), ("c_alpha_rear_n_per_rad", 0.05),
                     ("yaw_inertia_kgm2", 0.10)):
        assert got[key].value == pytest.approx(getattr(true, key), rel=tol), key
        assert got[key].sigma is not None and got[key].sigma > 0
    assert cal.vehicle.c_alpha_front_n_per_rad == pytest.approx(got["c_alpha_front_n_per_rad"].value)
    assert cal.residuals_after["yaw_rate"] < 0.5 * cal.residuals_before["yaw_rate"]


@pytest.mark.parametrize("at_bound", ["keep", "prior"])
def test_a_parameter_pressed_to_its_bound_keeps_the_bound_or_returns_to_its_prior(prior, at_bound):
    """A rear stiffness 3x the prior's lies beyond the calibration's 2.5x bound: "keep" reports the bound (with
    a note), "prior" gives it back its prior as not identifiable and refits the front alone."""
    true = prior.replace(c_alpha_rear_n_per_rad=3.0 * prior.c_alpha_rear_n_per_rad)
    log = _logged(true, M.sine_steer(80, 60.0, 0.8, cycles=4), 0.9, 0.9)
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad"),
                      hold=(), at_bound=at_bound)
    rear = next(p for p in cal.parameters if p.key == "c_alpha_rear_n_per_rad")
    front = next(p for p in cal.parameters if p.key == "c_alpha_front_n_per_rad")
    if at_bound == "keep":
        assert rear.identifiable and rear.value == pytest.approx(2.5 * prior.c_alpha_rear_n_per_rad, rel=1e-4)
        assert any("c_alpha_rear_n_per_rad ended at its upper calibration bound" in n for n in cal.notes)
    else:
        assert not rear.identifiable and rear.value == prior.c_alpha_rear_n_per_rad
        assert "upper calibration bound" in rear.reason
        assert front.identifiable and cal.vehicle.c_alpha_rear_n_per_rad == prior.c_alpha_rear_n_per_rad
    with pytest.raises(C.CalibrationError, match="at_bound"):
        C.calibrate([log], prior, at_bound="clip")


def test_a_planted_tire_form_is_chosen_over_the_priors_and_its_stiffness_recovered(prior):
    """A car whose tires are a steep brush curve with stiffness linear in load (a Magic-Formula-like tire):
    fitted from the prior's Fiala form the stiffnesses would compensate; the form of ``COARSE_TIRE_FORMS``
    fits lower and is kept, with the planted stiffnesses within 5 %."""
    shape, peak = C.COARSE_TIRE_FORMS[0]
    true = prior.replace(c_alpha_front_n_per_rad=1.1 * prior.c_alpha_front_n_per_rad,
                         c_alpha_rear_n_per_rad=1.1 * prior.c_alpha_rear_n_per_rad,
                         fiala_shape=shape, c_alpha_peak_load_ratio=peak)
    log = _logged(true, M.sine_steer(80, 50.0, 0.6, cycles=2), 0.9, 0.9)  # up to 6.5 m/s^2
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad",
                                                       "fiala_shape", "c_alpha_peak_load_ratio"), max_nfev=8)
    kept = next(n for n in cal.notes if "kept, the lowest fitted cost" in n)
    assert kept.startswith(f"tire form fiala_shape {shape:.3g}") and "the prior's: fitted cost" in kept
    assert cal.vehicle.fiala_shape == pytest.approx(shape, rel=0.05)  # identifiable here: fitted from the form
    assert cal.vehicle.c_alpha_peak_load_ratio > 0.8 * peak
    for key in ("c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad"):
        assert getattr(cal.vehicle, key) == pytest.approx(getattr(true, key), rel=0.05), key


def test_the_yaw_inertia_is_held_at_the_sidecar_value_unless_freed(prior):
    """Held by default (a measured number): even where the log says otherwise it keeps its prior, is reported
    held, and the stiffnesses are fitted around it."""
    true = prior.replace(c_alpha_front_n_per_rad=1.15 * prior.c_alpha_front_n_per_rad,
                         yaw_inertia_kgm2=1.12 * prior.yaw_inertia_kgm2)
    log = _logged(true, M.sine_steer(80, 60.0, 0.8, cycles=2), 0.9, 0.9)
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad", "yaw_inertia_kgm2"),
                      max_nfev=6)
    got = {p.key: p for p in cal.parameters}
    assert list(got) == ["c_alpha_front_n_per_rad", "yaw_inertia_kgm2"]  # the registry's order
    iz = got["yaw_inertia_kgm2"]
    assert not iz.identifiable and iz.value == iz.prior == prior.yaw_inertia_kgm2 and "held" in iz.reason
    assert cal.vehicle.yaw_inertia_kgm2 == prior.yaw_inertia_kgm2
    assert got["c_alpha_front_n_per_rad"].identifiable
    with pytest.raises(C.CalibrationError) as err:
        C.calibrate([log], prior, hold=("yaw_inertia",))
    assert err.value.field == "hold" and "yaw_inertia" in str(err.value)


def test_a_banked_log_is_replayed_on_its_road(prior):
    """A sine steer on a 3 deg bank with 2 % grade (the log's bank_rad, grade_rad columns): the replays run on
    that road, so the planted stiffness is found as on a level road and the road's columns reach the fit."""
    true = prior.replace(c_alpha_front_n_per_rad=1.15 * prior.c_alpha_front_n_per_rad)
    res = simulate(Run(true, M.sine_steer(80, 60.0, 0.8, cycles=2), Road.uniform(0.9).tilted(np.radians(3.0), 0.02),
                       sensor_noise=SensorNoise(), seed=4))
    log = LoggedTest(res.frame, prior, {"mu": 0.9}, {}, None)
    assert {"bank_rad", "grade_rad"} <= set(C.used_frame(log).columns)
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad"), max_nfev=6)
    front = next(p for p in cal.parameters if p.key == "c_alpha_front_n_per_rad")
    assert front.identifiable
    assert front.value == pytest.approx(true.c_alpha_front_n_per_rad, rel=0.05)
    assert cal.residuals_after["ay"] < 0.5 * cal.residuals_before["ay"]


def test_planted_friction_is_recovered_on_a_limit_maneuver(prior):
    """Friction 0.6 on a sine steer that uses about 95 % of it; the prior says 0.8."""
    true = prior.replace(c_alpha_front_n_per_rad=1.1 * prior.c_alpha_front_n_per_rad)
    log = _logged(true, M.sine_steer(60, 95.0, 0.5, cycles=2), 0.6, 0.8)
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad",
                                                       "mu"))
    mu = next(p for p in cal.parameters if p.key == "mu")
    assert mu.identifiable
    assert abs(mu.value - 0.6) <= 0.05
    assert mu.lower_bound <= 0.6 + 1e-9  # what the log proves never exceeds the road
    assert cal.mu == pytest.approx(mu.value)
    front = next(p for p in cal.parameters if p.key == "c_alpha_front_n_per_rad")
    assert front.value == pytest.approx(true.c_alpha_front_n_per_rad, rel=0.05)


def test_friction_below_the_limit_is_only_a_lower_bound(prior):
    log = _logged(prior, M.sine_steer(80, 30.0, 0.8, cycles=2), 0.9, 0.9)
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad", "mu"))
    mu = next(p for p in cal.parameters if p.key == "mu")
    assert not mu.identifiable and mu.sigma is None
    assert mu.value == 0.9 and cal.mu == 0.9
    peak = float(np.max(np.hypot(log.frame.ax, log.frame.ay))) / G
    assert 0.5 * peak < mu.lower_bound <= peak


def test_a_log_that_excites_nothing_identifies_nothing_and_changes_nothing(prior):
    log = _logged(prior, M.straight(60, 4.0), 0.9, 0.9)
    cal = C.calibrate([log], prior)
    assert cal.fitted == []
    assert all(not p.identifiable and p.value == p.prior and p.sigma is None for p in cal.parameters)
    assert cal.vehicle == prior and cal.mu == 0.9


def test_vy_and_sideslip_are_not_seen(prior):
    log = _logged(prior, M.lane_change(70, 40.0, double=False), 0.9, 0.9)
    frame = C.used_frame(log)
    assert "vy" not in frame.columns and "beta" not in frame.columns
    assert set(frame.columns) == set(C.USED_COLUMNS)


def test_a_diverging_replay_is_a_penalty_not_a_crash(prior, monkeypatch):
    log = _logged(prior, M.sine_steer(70, 40.0, 0.8, cycles=2), 0.9, 0.9)
    real = C.simulate

    def failing(runs, **options):
        results = real(runs)
        for r in results:  # every stiffer front axle "diverges" half-way
            if r.run.vehicle.c_alpha_front_n_per_rad > 1.001 * prior.c_alpha_front_n_per_rad:
                r.frame = r.frame.iloc[: len(r.frame) // 2]
                r.status = "failed"
        return results

    monkeypatch.setattr(C, "simulate", failing)
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad"), max_nfev=4)
    assert cal.failed_replays > 0
    assert cal.vehicle.c_alpha_front_n_per_rad <= 1.001 * prior.c_alpha_front_n_per_rad


def test_logs_on_different_roads_are_refused(prior):
    a = _logged(prior, M.straight(60, 2.0), 0.9, 0.9)
    b = _logged(prior, M.straight(60, 2.0), 0.5, 0.5)
    with pytest.raises(C.CalibrationError) as err:
        C.calibrate([a, b], prior)
    assert err.value.field == "mu"


def test_every_known_candidate_holds_its_prior_in_bounds(prior):
    import dataclasses

    fields = {f.name for f in dataclasses.fields(prior)}
    for c in C.CANDIDATES:
        if c.key not in fields and c.key != C.FRICTION:
            continue  # a key of a simulator form not in this Vehicle: skipped by calibrate
        p = 0.9 if c.key == C.FRICTION else getattr(prior, c.key)
        lo, hi = c.theta_bounds(p)
        assert lo <= 0.0 < hi, c.key
        assert c.value(p, c.theta(p, 1.1 * p)) == pytest.approx(1.1 * p)


def test_a_friction_prior_below_what_the_log_proves_is_raised_to_the_lower_bound(prior):
    log = _logged(prior, M.sine_steer(60, 70.0, 0.5, cycles=2), 0.9, 0.3)
    cal = C.calibrate([log], prior, candidates=_subset("mu"), max_nfev=3)
    mu = next(p for p in cal.parameters if p.key == "mu")
    assert mu.prior == 0.3 and mu.lower_bound > 0.4
    assert mu.value >= mu.lower_bound - 1e-9 and cal.mu >= mu.lower_bound - 1e-9


def test_a_parameter_set_the_vehicle_refuses_is_a_penalty_not_a_crash(prior):
    """Bounds wider than the Vehicle allows: the finite-difference step reaches a front roll share of 1.1."""
    log = _logged(prior, M.sine_steer(70, 40.0, 0.8, cycles=2), 0.9, 0.9)
    wide = C.Candidate("roll_stiffness_front_share", -0.5, 1.5, "linear", 0.5, ("yaw_rate", "ay"))
    cal = C.calibrate([log], prior, candidates=(wide,), max_nfev=3)
    assert cal.failed_replays > 0
    assert 0.0 <= cal.vehicle.roll_stiffness_front_share <= 1.0


def test_a_fit_that_ends_worse_than_the_prior_keeps_the_prior(prior, monkeypatch):
    """If the least squares ends off its basin (seen on a 200 s race-car log: residuals up by half), the car is
    not changed: every parameter keeps its prior and a note says why."""
    import scipy.optimize

    true = prior.replace(c_alpha_front_n_per_rad=1.15 * prior.c_alpha_front_n_per_rad)
    log = _logged(true, M.sine_steer(80, 60.0, 0.8, cycles=2), 0.9, 0.9)

    class Far:
        def __init__(self, x0, lo, hi):
            self.x, self.cost, self.nfev = np.asarray(hi, dtype=float) - 1e-6, 0.0, 1

    monkeypatch.setattr(scipy.optimize, "least_squares",
                        lambda fun, x0, jac=None, bounds=None, **kw: Far(x0, *bounds))
    cal = C.calibrate([log], prior, candidates=_subset("c_alpha_front_n_per_rad"))
    assert not any(p.identifiable for p in cal.parameters)
    assert cal.vehicle.c_alpha_front_n_per_rad == pytest.approx(prior.c_alpha_front_n_per_rad)
    assert any("the prior is kept" in n for n in cal.notes)
    assert cal.residuals_after == pytest.approx(cal.residuals_before)


def test_a_failed_replay_keeps_the_samples_it_reached_and_pays_the_penalty_for_the_rest(prior):
    t = np.arange(8) * 0.025
    log = pd.DataFrame({"t": t, **{c: np.zeros_like(t) for c in C.RESIDUAL_CHANNELS}})
    sigma = {c: 1.0 for c in C.RESIDUAL_CHANNELS}
    prob = C._Problem(prior, [log], ["log"], 0.9, [], np.array([]), [sigma], C.DriverSettings(), None)
    prob.penalty = 77.0
    sim = log.iloc[:5].copy()
    sim["yaw_rate"] = 0.5
    r = prob._residual(0, sim, True).reshape(len(C.RESIDUAL_CHANNELS), len(t))
    j = C.RESIDUAL_CHANNELS.index("yaw_rate")
    assert np.all(r[j, :5] == 0.5 * C.CHANNEL_WEIGHT["yaw_rate"])
    assert np.all(r[:, 5:] == 77.0)
    assert np.all(r[[k for k in range(len(C.RESIDUAL_CHANNELS)) if k != j], :5] == 0.0)


@pytest.fixture(scope="module")
def balance_log(prior):
    """A noisy sine steer of a d_class whose front stiffness is 15 % above the preset's and rear 10 % below."""
    true = prior.replace(c_alpha_front_n_per_rad=1.15 * prior.c_alpha_front_n_per_rad,
                         c_alpha_rear_n_per_rad=0.9 * prior.c_alpha_rear_n_per_rad)
    return _logged(true, M.sine_steer(80, 60.0, 0.8, cycles=2), 0.9, 0.9), true


def _score_rear(pairs):
    """A replay score that prefers a stiff rear: the replays' mean |vy| (the log frames carry no vy)."""
    assert all("vy" not in log.columns for log, _ in pairs)
    return float(np.mean([np.mean(np.abs(sim["vy"].to_numpy())) for _, sim in pairs]))


@pytest.mark.parametrize("criterion", ["cost", "score"])
def test_restricted_fits_hold_each_key_and_the_lowest_criterion_is_kept(prior, balance_log, criterion):
    """One fit per restricted key besides the free one: each is the fit with that key also held (two paths, the
    same car), the kept one has the lowest cost (the free fit: the model is exact) or the lowest score."""
    log, true = balance_log
    stiff = _subset("c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad")
    score = _score_rear if criterion == "score" else None
    cal = C.calibrate([log], prior, candidates=stiff, hold=(), max_nfev=6, restricted=C.RESTRICTED_FITS,
                      score=score)
    assert [f.held for f in cal.fits][1:] != [] and sorted(f.held for f in cal.fits) == ["", *C.RESTRICTED_FITS]
    values = [f.cost if score is None else f.score for f in cal.fits]
    assert values[0] == min(values)
    if score is None:
        assert cal.fits[0].held == ""
        for key in ("c_alpha_front_n_per_rad", "c_alpha_rear_n_per_rad"):
            assert getattr(cal.vehicle, key) == pytest.approx(getattr(true, key), rel=0.05), key
    else:  # the weak planted rear lets the car slide: holding the rear at the (stiffer) prior keeps vy smallest
        assert cal.fits[0].held == "c_alpha_rear_n_per_rad"
        rear = next(p for p in cal.parameters if p.key == "c_alpha_rear_n_per_rad")
        assert not rear.identifiable and "lowest score" in rear.reason
    kept = cal.fits[0]
    alone = C.calibrate([log], prior, candidates=stiff, hold=(kept.held,) if kept.held else (), max_nfev=6)
    assert alone.vehicle == cal.vehicle and alone.cost == kept.cost
    assert cal.n_replays > alone.n_replays and any("3 fits tried" in n for n in cal.notes)


def test_restricting_an_unknown_key_is_refused(prior, balance_log):
    with pytest.raises(C.CalibrationError) as err:
        C.calibrate([balance_log[0]], prior, restricted=("c_alpha_middle",))
    assert err.value.field == "restricted" and "c_alpha_middle" in str(err.value)
