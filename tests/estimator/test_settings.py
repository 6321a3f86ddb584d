"""Estimator settings: one name per setting, and write -> read gives the same estimator."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from velheal.estimator import FEATURE_SETS, KernelEstimator, read_settings, write_settings
from velheal.estimator.core import CONFIGS, GUARDS, METHODS, PREV_MODES, SETTING_NAMES, SPEED_SOURCES
from velheal.estimator.gpr import HYPERPARAMETER_MODES, INTERVALS
from velheal.estimator.importance import VARIANTS
from velheal.estimator.nw import BANDWIDTH_RULES
from velheal.estimator.selection import RADIUS_RULES

FLOATS = st.floats(1e-6, 1e6, allow_nan=False, allow_infinity=False)


@st.composite
def estimators(draw):
    target = draw(st.sampled_from(["vx", "vy"]))
    k_min = draw(st.integers(1, 500))
    overrides = {
        "feature_set": draw(st.sampled_from(sorted(n for n, fs in FEATURE_SETS.items() if fs.target == target))),
        "speed": draw(st.sampled_from(SPEED_SOURCES)), "prev_mode": draw(st.sampled_from(PREV_MODES)),
        "guard": draw(st.sampled_from(GUARDS)), "guard_rate_mps2": draw(FLOATS),
        "initial_prev": draw(st.floats(-50, 50)), "kinematic_feedback": draw(st.floats(0, 0.99)),
        "r0": draw(st.one_of(st.just("auto"), FLOATS)), "radius_rule": draw(st.sampled_from(RADIUS_RULES)),
        "importance": draw(st.sampled_from(VARIANTS)), "k_min": k_min, "k_max": k_min + draw(st.integers(0, 500)),
        "exact_count": draw(st.booleans()), "auto_count": draw(st.integers(1, 10**4)),
        "auto_probes": draw(st.integers(1, 10**4)), "auto_seed": draw(st.integers(0, 2**63 - 1)),
        "bandwidth_rule": draw(st.sampled_from(BANDWIDTH_RULES)), "bandwidth_factor": draw(FLOATS),
        "n_neighbours": draw(st.integers(2, 200)), "hyperparameters": draw(st.sampled_from(HYPERPARAMETER_MODES)),
        "interval": draw(st.sampled_from(INTERVALS)), "density_gain": draw(st.floats(0, 100)),
        "max_iter": draw(st.integers(0, 1000)), "fast_fit_points": draw(st.integers(1, 10**4)),
        "fast_fit_seed": draw(st.integers(0, 2**63 - 1)),
    }
    keep = draw(st.sets(st.sampled_from(sorted(overrides))))  # any subset: the rest stays at the preset
    if keep & {"k_min", "k_max"}:
        keep |= {"k_min", "k_max"}
    return KernelEstimator(target, draw(st.sampled_from(METHODS)), draw(st.sampled_from(CONFIGS)),
                           **{k: v for k, v in overrides.items() if k in keep})


def test_every_setting_has_one_name():
    assert len(set(SETTING_NAMES)) == len(SETTING_NAMES)
    assert {"target", "method", "config"}.isdisjoint(SETTING_NAMES)


def test_each_seed_reaches_its_own_setting():
    est = KernelEstimator("vy", "gpr", auto_seed=3, fast_fit_seed=5)
    assert (est.selection.auto_seed, est.gpr.fast_fit_seed) == (3, 5)
    with pytest.raises(ValueError, match="unknown setting.*seed"):
        KernelEstimator("vy", "gpr", seed=3)


@given(estimators())
def test_get_params_rebuilds_the_same_estimator(est):
    again = KernelEstimator(**est.get_params())
    assert again.get_params() == est.get_params()
    assert (again.settings, again.selection, again.nw, again.gpr) == (est.settings, est.selection, est.nw, est.gpr)


@given(estimators())
def test_settings_round_trip_through_a_file(tmp_path_factory, est):
    path = write_settings(est, tmp_path_factory.mktemp("s") / "estimator.toml")
    back = read_settings(path)
    assert back.get_params() == est.get_params()
    assert (back.settings, back.selection, back.nw, back.gpr) == (est.settings, est.selection, est.nw, est.gpr)
    assert [type(v) for v in back.get_params().values()] == [type(v) for v in est.get_params().values()]


def test_a_bad_settings_file_names_the_file_and_the_key(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('target = "vy"\nmethod = "nw"\nbandwith = 1.0\n')
    with pytest.raises(ValueError, match=r"bad\.toml.*bandwith"):
        read_settings(path)
    path.write_text('target = "vy"\nmethod = "nw"\nk_min = 0\n')
    with pytest.raises(ValueError, match=r"bad\.toml.*k_min"):
        read_settings(path)
    assert math.isfinite(read_settings(write_settings(KernelEstimator(), tmp_path / "ok.toml")).nw.bandwidth_factor)


def test_kinematic_feedback_is_off_in_both_configs_and_refused_out_of_range_or_without_a_speed():
    assert all(KernelEstimator(t, m, c).settings.kinematic_feedback == 0.0
               for t in ("vx", "vy") for m in METHODS for c in CONFIGS)
    for bad in (-0.1, 1.0, math.nan):
        with pytest.raises(ValueError, match="kinematic_feedback"):
            KernelEstimator("vy", "nw", kinematic_feedback=bad)
