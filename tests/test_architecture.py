"""The package's shape: the import-linter contracts of pyproject.toml hold, and estimation runs where MuJoCo and
dm_control are absent."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from velheal.estimator import ReferenceStore
from velheal.healing.constants import vehicle_constants
from velheal.models.logio import data_root, read_log

ROOT = Path(__file__).resolve().parents[1]


def test_the_layering_contracts_hold():
    lint = Path(sys.executable).with_name("lint-imports")
    run = subprocess.run([str(lint), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "3 kept, 0 broken" in run.stdout


BLOCKER = textwrap.dedent("""
    import importlib.abc, sys

    class NoSimulator(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("mujoco", "dm_control"):
                raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)", name=name)
            return None

    sys.meta_path.insert(0, NoSimulator())
    import json
    from velheal.pipelines.cli import main
    for argv in json.loads(sys.argv[1]):
        code = main(argv)
        if code:
            sys.exit(f"{argv[0]} exited {code}")
    assert not any(m.split(".")[0] in ("mujoco", "dm_control") for m in sys.modules), "a simulator was imported"
""")


def _run_blocked(*commands: list[str]) -> subprocess.CompletedProcess:
    """The commands, one after the other, in one interpreter where mujoco and dm_control cannot be imported."""
    return subprocess.run([sys.executable, "-c", BLOCKER, json.dumps(commands)], capture_output=True, text=True,
                          timeout=600)


def test_the_blocker_does_block_mujoco():
    run = subprocess.run([sys.executable, "-c", BLOCKER.replace("from velheal.pipelines.cli import main",
                                                                "import mujoco")], capture_output=True, text=True)
    assert run.returncode != 0 and "blocked by the test" in run.stderr


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    """A store from two shipped logs (no simulator involved), and a third shipped log to estimate."""
    logs = data_root() / "logs"
    rows = []
    for name in ("lat1_dlc_85kph_dry", "lat2_step_steer_70kph"):
        test = read_log(logs / f"{name}.parquet")
        rows.append(ReferenceStore.rows_of(test.frame, vehicle_constants(test.vehicle), test=name))
    path = tmp_path_factory.mktemp("tiny") / "store"
    ReferenceStore.from_rows(pd.concat(rows, ignore_index=True)).write(path)
    return path, logs / "lat3_low_speed_step_steer_wet_noisy.parquet"


def test_estimate_and_compare_run_without_mujoco_and_dm_control(tiny_store, tmp_path):
    store, log = tiny_store
    methods = ("nw", "gpr", "kf")
    estimates = [["estimate", str(log), "--reference", str(store), "--target", "vy", "--method", m,
                  "--out", str(tmp_path / f"{m}.parquet")] for m in methods]
    compare = ["compare", str(log), "--reference", str(store), *(a for m in methods for a in ("--method", m)),
               "--target", "vy", "--out", str(tmp_path / "cmp"), "--quiet"]
    run = _run_blocked(*estimates, compare)
    assert run.returncode == 0, run.stderr
    n = len(read_log(log).frame)
    for m in methods:
        f = pd.read_parquet(tmp_path / f"{m}.parquet")
        assert len(f) == n and f["estimate"].notna().all()
    assert sorted(pd.read_csv(tmp_path / "cmp" / "metrics.csv")["method"]) == sorted(methods)
