"""Speed tracking of a logged profile and the maneuver specs."""

import numpy as np
import pytest

from velheal.models.logio import load_vehicle, preset_names
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, simulate


def _logged_profile():
    """A 40 Hz 'logged' test: 20 -> 100 -> 20 kph at 1.5 / 4 m/s^2 with mild sine steering and speed ripple."""
    m = M.accel_brake(20, 100, 1.5, 4.0, swa_deg=10, steer_freq_hz=0.3)
    t = np.arange(0.0, m.duration_s, 0.025)
    vx = m.vx(t) + 0.3 * np.sin(2 * np.pi * 0.2 * t)
    return t, vx, M.replay(t, m.swa(t), vx)


# columns: preset, road friction
TRACKING_CASES = [(p, mu) for p in preset_names() for mu in (0.5, 0.9)]


@pytest.mark.parametrize("preset,mu", TRACKING_CASES)
def test_pid_tracks_a_logged_speed_profile_within_half_a_kph(preset, mu):
    t, vx, man = _logged_profile()
    res = simulate(Run(load_vehicle(preset), man, Road.uniform(mu)))
    err_kph = (res.frame.vx.to_numpy() - np.interp(res.frame.t, t, vx)) * 3.6
    assert res.status == "ok"
    assert np.sqrt(np.mean(err_kph ** 2)) <= 0.5


def test_unreachable_acceleration_on_ice_is_friction_limited_without_windup():
    """Demand 20 -> 40 kph in 1 s on mu 0.15 (FWD): TC keeps the slip near the peak, the car accelerates at
    about mu g times the front axle's load share, and reaches 40 kph without the overshoot a wound-up integral
    would cause."""
    v = load_vehicle("d_class")
    man = M.Maneuver("ice launch", M.NoSteer(), M.SpeedPoints((0, 1, 2, 20), (20, 20, 40, 40)), 20.0)
    res = simulate(Run(v, man, Road.uniform(0.15)))
    f = res.frame
    launch = f[(f.t > 2.0) & (f.vx < 38 / 3.6)]
    # TC uses 95 % of the front tires' capacity; rolling resistance takes f_r g
    a_limit = 0.95 * 0.15 * 9.81 * v.cg_to_rear_m / v.wheelbase_m - v.rolling_resistance * 9.81
    assert np.gradient(launch.vx, launch.t).mean() == pytest.approx(a_limit, rel=0.15)
    kappa_sl = 3 * 0.15 / 21.687  # 3 mu F_z / C_kappa with C_kappa = PKX1 F_z
    assert np.percentile(launch.kappa_fl, 95) <= 1.3 * kappa_sl
    assert f.vx.max() <= 40 / 3.6 + 1 / 3.6


def test_flick_profile_counter_steers_beyond_the_first_step():
    f = M.Flick(swa_deg=100, counter_ratio=1.5, hold_s=0.8, ramp_s=0.2, t_start_s=1.0)
    t = np.linspace(0, 4, 4001)
    swa = np.degrees(f.swa(t))
    assert swa.max() == pytest.approx(100, abs=1e-6)
    assert swa.min() == pytest.approx(-150, abs=1e-6)
    assert t[np.argmax(swa)] < t[np.argmin(swa)]


def test_acceleration_in_turn_ramps_from_10_to_150_kph_at_its_slope():
    m = M.acceleration_in_turn(swa_deg=60, slope_mps2=2.0)
    t = np.linspace(0, m.duration_s, 2001)
    v = m.vx(t) * 3.6
    assert v[0] == pytest.approx(10) and v[-1] == pytest.approx(150)
    slope = np.gradient(m.vx(t), t)
    assert slope.max() == pytest.approx(2.0, rel=1e-6)
    assert np.degrees(m.swa(t[-1])) == pytest.approx(60)


def test_double_lane_change_is_two_opposite_sine_periods():
    m = M.lane_change(80, 60.0, double=True, period_s=2.0)
    t = np.linspace(0, m.duration_s, 5001)
    swa = m.swa(t)
    assert abs(np.trapezoid(swa, t)) < 1e-3  # returns to the original lane heading
    assert np.degrees(swa.max()) == pytest.approx(60, rel=1e-3)


@pytest.fixture(scope="module")
def equinox():
    return load_vehicle("chevrolet_equinox")


def test_the_compile_notice_is_given_only_when_no_build_is_cached(monkeypatch, equinox):
    import io

    from velheal.sim import simulator as S

    simulate(Run(equinox, M.straight(60, 0.1)))  # compiled or loaded: a build of this source is on disk now
    assert S.kernel_cached() is True
    monkeypatch.setitem(S._NOTICE, "given", False)
    monkeypatch.setattr(type(S.K.run), "signatures", property(lambda self: []))  # as in a fresh process
    assert S.compile_notice(io.StringIO()) is False  # cached: nothing said
    monkeypatch.setattr(S.K.run._cache._cache_file, "_source_stamp", ("another", "source"))  # the code changed
    assert S.kernel_cached() is False
    out = io.StringIO()
    assert S.compile_notice(out) is True and "compiling" in out.getvalue()
    assert S.compile_notice(out) is False  # once per process


def test_a_second_process_loads_the_step_loop_from_the_disk_cache(equinox):
    """numba's cache=True works for the installed package: a fresh process compiles nothing."""
    import subprocess
    import sys

    simulate(Run(equinox, M.straight(60, 0.1)))
    code = ("from velheal.models.logio import load_vehicle; from velheal.sim import maneuvers as M;"
            "from velheal.sim import simulator as S;"
            "S.simulate(S.Run(load_vehicle('chevrolet_equinox'), M.straight(60, 0.1)));"
            "print(S.K.run.stats.cache_hits and sum(S.K.run.stats.cache_hits.values()),"
            " sum(S.K.run.stats.cache_misses.values()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    hits, misses = map(int, out.stdout.split())
    assert (hits, misses) == (1, 0) and "compiling" not in out.stderr

LOAD_PROBE = """
import sys
from velheal.models.logio import load_vehicle
from velheal.sim import maneuvers as M
from velheal.sim import simulator as S
if sys.argv[1] == "numba":  # numba's own load: the target context refreshed first
    S.K.run._cache.load_overload = type(S.K.run._cache).load_overload.__get__(S.K.run._cache)
res = S.simulate(S.Run(load_vehicle("chevrolet_equinox"), M.step_steer(60, 90, 1.0)))
print(res.rows.tobytes().hex() == sys.stdin.read().strip(), "numba.np.polynomial.polynomial_functions" in sys.modules,
      sum(S.K.run.stats.cache_hits.values()))
"""


def test_the_cached_loop_loads_without_the_compilers_registries_and_gives_the_same_numbers(equinox):
    """A process that only simulates does not pay for numba's implementation registries (0.33 s): the loop
    loaded so gives the same bits as when numba refreshes its target context before loading it."""
    import subprocess
    import sys

    from velheal.sim import simulator as S

    assert "load_overload" in vars(S.K.run._cache)
    expected = simulate(Run(equinox, M.step_steer(60, 90, 1.0))).rows.tobytes().hex()
    seen = {}
    for how in ("velheal", "numba"):
        out = subprocess.run([sys.executable, "-c", LOAD_PROBE, how], input=expected, capture_output=True,
                             text=True, check=True)
        seen[how] = out.stdout.split()
    assert seen["velheal"] == ["True", "False", "1"]  # same bits, registries never loaded, from the disk cache
    assert seen["numba"] == ["True", "True", "1"]
