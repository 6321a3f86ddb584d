"""The README's main job, in its quick form (slow: about two minutes)."""

import re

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
    index = (out / "index.html").read_text()
    assert all((out / s).is_file() for s in re.findall(r'<img src="([^"]+)"', index))
