"""``velheal regen``: one logged test per friction value, bad input refused with exit 2 and nothing written."""

import hashlib

import numpy as np
import pandas as pd
import pytest

from velheal.models.logio import read_log, write_log
from velheal.pipelines.cli import main
from velheal.sim import maneuvers as M
from velheal.sim.simulator import Road, Run, simulate


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    from velheal.models.logio import load_vehicle

    v = load_vehicle("d_class")
    res = simulate(Run(v, M.lane_change(60, 90.0, double=False), Road.uniform(0.8)))
    d = tmp_path_factory.mktemp("log")
    return write_log(d / "slc60.parquet", res.frame, v, test={"mu": 0.8})


def _digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_regen_writes_one_log_per_mu_with_the_mu_in_the_name(logged, tmp_path, capsys):
    out = tmp_path / "regen"
    assert main(["regen", str(logged), "--mu", "0.3", "--mu", "0.9", "--out", str(out), "--quiet"]) == 0
    names = sorted(p.name for p in out.glob("*.parquet"))
    assert names == ["slc60_mu0.3.parquet", "slc60_mu0.9.parquet"]
    low, high = (read_log(out / n, require=["vx", "vy"]) for n in names)
    assert low.mu == 0.3 and high.mu == 0.9 and low.test["source"] == "regen"
    # swa applied directly, vx tracked
    orig = read_log(logged).frame
    np.testing.assert_allclose(high.frame.swa.to_numpy(), orig.swa.to_numpy()[: len(high.frame)], atol=1e-9)
    assert np.sqrt(np.mean((high.frame.vx.to_numpy() - orig.vx.to_numpy()) ** 2)) * 3.6 < 0.5
    # low friction saturates: less lateral acceleration than on the high-friction road
    assert low.frame.ay.abs().max() <= 0.3 * 9.81 * 1.05
    assert high.frame.ay.abs().max() > 1.5 * 0.3 * 9.81


def test_regen_default_frictions_are_the_thesis_list(logged, tmp_path):
    out = tmp_path / "r"
    assert main(["regen", str(logged), "--out", str(out), "--quiet"]) == 0
    assert sorted(p.name for p in out.glob("*.parquet")) == [f"slc60_mu{m}.parquet" for m in ("0.3", "0.5", "0.7", "0.9")]


def test_regen_is_deterministic_to_the_byte(logged, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        assert main(["regen", str(logged), "--mu", "0.5", "--out", str(d), "--quiet"]) == 0
    assert _digest(a) == _digest(b)


def _broken(tmp_path, logged, change):
    frame = pd.read_parquet(logged)
    frame = change(frame)
    p = tmp_path / "bad.parquet"
    frame.to_parquet(p, index=False)
    (tmp_path / "bad.vehicle.toml").write_text(logged.with_name("slc60.vehicle.toml").read_text())
    return p


# columns: how the log is broken, text the error must contain
BAD_LOGS = [
    (lambda f: f.drop(columns="vx"), "column 'vx'"),
    (lambda f: f.assign(swa=np.degrees(f.swa) * 10), "column 'swa'"),
    (lambda f: f.assign(vx=f.vx.where(f.index != 7, np.inf)), "row 8"),
]


@pytest.mark.parametrize("change,message", BAD_LOGS)
def test_bad_log_exits_2_naming_the_fault_and_writes_nothing(logged, tmp_path, capsys, change, message):
    bad = _broken(tmp_path, logged, change)
    out = tmp_path / "out"
    assert main(["regen", str(bad), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and "bad.parquet" in err
    assert not out.exists()


def test_missing_log_and_bad_mu_exit_2(logged, tmp_path, capsys):
    assert main(["regen", str(tmp_path / "nope.parquet"), "--out", str(tmp_path / "o")]) == 2
    assert "file is missing" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["regen", str(logged), "--mu", "abc", "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert not (tmp_path / "o").exists()


def test_sweep_with_an_unknown_vehicle_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["sweep", "--out", str(out), "--vehicle", "no_such_car", "--quiet"]) == 2
    assert "no_such_car" in capsys.readouterr().err
    assert not out.exists()


def test_sweep_with_a_bank_in_degrees_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["sweep", "--out", str(out), "--bank-rad", "3", "--quiet"]) == 2
    assert "--bank-rad" in capsys.readouterr().err
    assert not out.exists()


def test_every_command_has_help(capsys):
    for cmd in ("regen", "sweep", "build-reference", "heal", "estimate", "compare", "demo", "vehicles"):
        with pytest.raises(SystemExit) as exc:
            main([cmd, "--help"])
        assert exc.value.code == 0
        assert "usage: velheal" in capsys.readouterr().out


def test_regen_frictions_follow_the_calibration():
    from velheal.pipelines.regen import DEFAULT_MUS, regen_frictions

    mus, why = regen_frictions({"parameters": {"mu": {"value": 0.5, "identifiable": True}}})
    assert mus == [0.45, 0.475, 0.5, 0.525] and "around the calibrated friction 0.5" in why
    mus, why = regen_frictions({"parameters": {"mu": {"value": 1.0, "identifiable": False, "lower_bound": 0.62}}})
    assert mus == [0.62, 0.72, 0.82, 0.92] and "proved" in why
    assert regen_frictions(None)[0] == list(DEFAULT_MUS)
    assert regen_frictions({"parameters": {"mu": {"value": 1.0, "identifiable": False}}})[0] == list(DEFAULT_MUS)


def test_regen_frictions_from_the_log_start_at_what_it_proves(logged, tmp_path, capsys):
    """``--mu-from-log``: the log's peak use of its friction circle (a lower bound of its road's friction, here a
    0.8 road), then +0.1, +0.2, +0.3; a calibrated friction still comes first, a log that proves < 0.1 nothing."""
    from velheal.pipelines.regen import DEFAULT_MUS, regen_frictions
    from velheal.sim.calibrate import friction_lower_bound

    proven = friction_lower_bound(read_log(logged).frame)
    assert 0.3 < proven <= 0.8
    out = tmp_path / "regen"
    assert main(["regen", str(logged), "--mu-from-log", "--out", str(out), "--quiet"]) == 0
    expected = [round(proven + d, 3) for d in (0.0, 0.1, 0.2, 0.3)]
    assert sorted(read_log(p).mu for p in out.glob("*.parquet")) == pytest.approx(expected)
    assert "the log proves" in capsys.readouterr().err
    assert regen_frictions({"parameters": {"mu": {"value": 0.5, "identifiable": True}}}, proven_mu=0.7)[0] == \
        [0.45, 0.475, 0.5, 0.525]
    assert regen_frictions(None, proven_mu=0.05)[0] == list(DEFAULT_MUS)
    assert main(["regen", str(logged), "--mu-from-log", "--mu", "0.5", "--out", str(tmp_path / "both")]) == 2
    assert not (tmp_path / "both").exists()


def test_regen_carries_the_logs_bank_and_grade_into_its_runs(tmp_path):
    """A lane change simulated on a 3 deg bank and 2 deg grade, regenerated at its own friction: the runs are on
    the log's road (columns carried, the accelerometer's gravity offset reproduced), not on a level one."""
    from velheal.models.logio import load_vehicle

    v = load_vehicle("d_class")
    bank, grade = np.radians(3.0), np.radians(2.0)
    res = simulate(Run(v, M.lane_change(60, 60.0, double=False), Road.uniform(0.8).tilted(bank, grade)))
    log = write_log(tmp_path / "banked.parquet", res.frame, v, test={"mu": 0.8})
    out = tmp_path / "regen"
    assert main(["regen", str(log), "--mu", "0.8", "--out", str(out), "--quiet"]) == 0
    regen = read_log(out / "banked_mu0.8.parquet").frame
    assert np.allclose(regen["bank_rad"], bank) and np.allclose(regen["grade_rad"], grade)
    assert np.sqrt(np.mean((regen["ay"] - res.frame["ay"]) ** 2)) < 0.05
    assert np.sqrt(np.mean((regen["vy"] - res.frame["vy"]) ** 2)) < 0.02
    assert abs(regen["ax"].mean() - 9.81 * np.sin(grade)) < 0.05


def test_regen_refuses_a_bank_in_degrees_naming_the_column_and_row(logged, tmp_path, capsys):
    bad = _broken(tmp_path, logged, lambda f: f.assign(bank_rad=np.where(f.index >= 3, 3.0, 0.0)))
    out = tmp_path / "out"
    assert main(["regen", str(bad), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "column 'bank_rad', row 4" in err and "bad.parquet" in err
    assert not out.exists()


def test_regen_and_sweep_start_without_the_estimator():
    """A store's manifest is recognised by the command line's own copy of its name (kept equal here), so that a
    command that never reads a store does not pay for importing the estimator and scipy."""
    import subprocess
    import sys

    from velheal.estimator.store import MANIFEST
    from velheal.pipelines.cli import STORE_MANIFEST

    assert STORE_MANIFEST == MANIFEST
    code = ("import sys; from velheal.pipelines import cli, regen; cli._ensure_output_dir(cli.Path('x'));"
            "print(sorted(m for m in sys.modules if m.startswith(('velheal.estimator', 'scipy.stats'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_regen_in_a_worker_writes_the_bytes_of_simulating_here(logged, tmp_path):
    """The command line simulates in a process forked from its fork server; this process alone gives the same."""
    from velheal.pipelines.regen import regenerate

    here, there = tmp_path / "here", tmp_path / "there"
    here.mkdir()
    regenerate(logged, [0.4, 0.8], here, progress=False)
    assert main(["regen", str(logged), "--mu", "0.4", "--mu", "0.8", "--out", str(there), "--quiet"]) == 0
    assert _digest(here) == _digest(there)


def test_a_commands_imports_pause_the_collector_and_leave_it_as_found():
    import gc

    from velheal.pipelines.cli import _imports

    assert gc.isenabled()
    with _imports():
        assert not gc.isenabled()
    assert gc.isenabled()
    gc.disable()
    try:
        with _imports():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_simulation_commands_give_openblas_one_thread_unless_the_user_set_the_threads(monkeypatch):
    import os

    from velheal.healing.executor import THREAD_VARIABLES
    from velheal.pipelines import cli

    assert cli.BLAS_THREAD_VARIABLES == THREAD_VARIABLES
    for v in THREAD_VARIABLES:
        monkeypatch.delenv(v, raising=False)
    cli._one_blas_thread()
    assert os.environ["OPENBLAS_NUM_THREADS"] == "1"
    monkeypatch.delenv("OPENBLAS_NUM_THREADS")
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    cli._one_blas_thread()
    assert "OPENBLAS_NUM_THREADS" not in os.environ


def test_regen_whose_worker_breaks_simulates_here_and_says_so(logged, tmp_path):
    import concurrent.futures as cf

    from velheal.pipelines.regen import regenerate

    class Broken:
        def submit(self, *args, **kwargs):
            future = cf.Future()
            future.set_exception(cf.process.BrokenProcessPool("the worker died"))
            return future

    here, broken = tmp_path / "here", tmp_path / "broken"
    here.mkdir()
    broken.mkdir()
    regenerate(logged, [0.6], here, progress=False)
    with pytest.warns(RuntimeWarning, match="worker process failed.*simulated in this process"):
        regenerate(logged, [0.6], broken, progress=False, executor=Broken())
    assert _digest(here) == _digest(broken)


def test_regen_without_process_pools_simulates_here_and_says_so(logged, tmp_path, monkeypatch):
    """A system without POSIX semaphores cannot make a process pool: regen warns and simulates in its own
    process, writing the same bytes."""
    from velheal.healing import executor

    def no_pools(workers):
        raise NotImplementedError("This Python has no sem_open")

    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["regen", str(logged), "--mu", "0.5", "--out", str(a), "--quiet"]) == 0
    monkeypatch.setattr(executor, "process_pool", no_pools)
    with pytest.warns(RuntimeWarning, match="no worker process.*sem_open.*simulating in this process"):
        assert main(["regen", str(logged), "--mu", "0.5", "--out", str(b), "--quiet"]) == 0
    assert _digest(a) == _digest(b)
