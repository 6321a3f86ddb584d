"""The README's main job, in its quick form (slow: about two minutes)."""

import re

import pandas as pd
import pytest

from velheal.pipelines.cli import main


@pytest.mark.slow
def test_quick_demo_writes_tables_and_a_report_whose_figures_exist(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    for sub in ("compare_vy", "compare_vx", "compare_stanford"):
        assert (out / sub / "metrics.csv").is_file()
        html = (out / sub / "report.html").read_text()
        srcs = re.findall(r'<img src="([^"]+)"', html)
        assert srcs and all((out / sub / s).is_file() for s in srcs)
    # the calibrated car's regeneration of the step steer's first 10 s heals its held-back last 10 s
    cal = pd.read_csv(out / "compare_calibrated" / "metrics.csv")
    plain = cal["kernel"].fillna("") == ""
    nw = cal[(cal["method"] == "nw") & plain & cal["log"].str.endswith("_after10s")].set_index("reference")["rmse"]
    assert nw["healed_calibrated_regen"] < 0.5 * nw["base"]
    # arbitrated by the kinematics, the Equinox manifold keeps the flick's healing and spares the lane change
    arb = cal[(cal["method"] == "nw") & (cal["kernel"] == "arb")].set_index(["log", "reference"])["rmse"]
    base = cal[(cal["method"] == "nw") & plain & (cal["reference"] == "base")].set_index("log")["rmse"]
    assert arb[("lat6_flick_80kph_noisy", "healed_manifold")] < 0.5 * base["lat6_flick_80kph_noisy"]
    assert arb[("lat1_dlc_85kph_dry_noisy", "healed_manifold")] <= 1.1 * base["lat1_dlc_85kph_dry_noisy"]
    index = (out / "index.html").read_text()
    assert all((out / s).is_file() for s in re.findall(r'<img src="([^"]+)"', index))
