"""The restricted search of tools/fit_fused_noise.py reads its settings with their types and refuses unknown ones."""

import math

import pytest

from tools.fit_fused_noise import _parse_search


def test_search_values_take_the_setting_type():
    out = _parse_search(["gate_reset_steps=10,40", "bicycle_ay_growth=0.1,0.4", "kernel_feed_filter=true,false",
                         "gate_sigmas=4,inf"])
    assert out["gate_reset_steps"] == (10, 40) and all(type(v) is int for v in out["gate_reset_steps"])
    assert out["bicycle_ay_growth"] == (0.1, 0.4)
    assert out["kernel_feed_filter"] == (True, False)
    assert out["gate_sigmas"][0] == 4.0 and math.isinf(out["gate_sigmas"][1])


@pytest.mark.parametrize("spec", ["no_such_setting=1,2", "gate_sigmas", "gate_sigmas="])
def test_unknown_or_empty_search_is_refused(spec):
    with pytest.raises(SystemExit, match="--search-only"):
        _parse_search([spec])
