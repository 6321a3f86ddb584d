"""Where sweep batches run: the one local process-pool policy, and an unreachable Dask scheduler."""

import os
import subprocess
import sys
import time

from velheal.pipelines.cli import main

POOL_SCRIPT = """
import os, time
from velheal.healing.executor import process_pool


def slow_pid():
    time.sleep(0.5)
    return os.getpid()


if __name__ == "__main__":
    with process_pool(2) as pool:
        pids = set()
        while len(pids) < 2:
            pids |= {f.result() for f in [pool.submit(slow_pid) for _ in range(4)]}
        from multiprocessing import forkserver

        server = forkserver._forkserver._forkserver_pid  # the fork server the workers came from
        print(" ".join(map(str, sorted(pids) + ([server] if server else []))), flush=True)
        time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as fh:
            return not any(line.startswith("State:") and "Z" in line.split()[1] for line in fh)
    except FileNotFoundError:
        return False


def test_pool_workers_and_their_fork_server_end_when_their_parent_is_killed(tmp_path):
    from velheal.healing.executor import START_METHOD

    script = tmp_path / "pool.py"
    script.write_text(POOL_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]  # the two workers and the fork server
        assert len(pids) == (3 if START_METHOD == "forkserver" else 2) and all(_alive(p) for p in pids)
    finally:
        parent.kill()  # SIGKILL: no clean-up code of the parent runs
        parent.wait()
    deadline = time.monotonic() + 10.0
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [p for p in pids if _alive(p)]
    for p in left:
        os.kill(p, 9)
    assert left == []


SERVER_SCRIPT = """
import os, sys
from velheal.healing.executor import SIMULATOR_PRELOAD, process_pool, start_fork_server


def probe():
    kernel = sys.modules.get("velheal.sim.kernel")
    return kernel is not None and bool(kernel.run.signatures), os.environ.get("VELHEAL_PROBE")


if __name__ == "__main__":
    start_fork_server(SIMULATOR_PRELOAD)
    os.environ["VELHEAL_PROBE"] = "set after the server started"
    with process_pool(1) as pool:
        print(*pool.submit(probe).result(), sep="|")
"""


def test_workers_forked_from_the_server_start_with_the_loop_loaded_and_their_creators_environment(tmp_path):
    """The fork server imports the simulator and loads its compiled loop once; a worker forked from it has both
    before its first task, and runs in the environment its pool's creator has when it makes the pool."""
    from velheal.sim.simulator import kernel_cached, load_cached_kernel

    if kernel_cached() is not True:  # a fresh checkout: compile (and cache) it here first
        from velheal.sim.simulator import warm_kernel

        warm_kernel()
    assert load_cached_kernel()
    script = tmp_path / "server.py"
    script.write_text(SERVER_SCRIPT)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "True|set after the server started"


def test_where_there_is_no_fork_server_the_pool_spawns_its_workers(monkeypatch):
    from velheal.healing import executor

    monkeypatch.setattr(executor, "START_METHOD", "spawn")
    monkeypatch.setenv("VELHEAL_PROBE", "spawned")
    with executor.process_pool(1) as pool:
        assert pool._mp_context.get_start_method() == "spawn"
        assert pool.submit(eval, "__import__('os').environ.get('VELHEAL_PROBE')").result() == "spawned"


def test_an_unreachable_scheduler_fails_in_seconds_with_one_line_and_leaves_nothing(tmp_path, capsys):
    out = tmp_path / "sweep"
    started = time.monotonic()
    assert main(["sweep", "--out", str(out), "--scheduler", "tcp://127.0.0.1:9", "--quiet"]) == 1
    assert time.monotonic() - started < 10.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tcp://127.0.0.1:9" in err[0] and "cannot connect" in err[0]
    assert not out.exists()


class _Recorder:
    """An executor that records what is submitted and runs nothing."""

    def __init__(self):
        self.calls = []

    def submit(self, fn, *args):
        import concurrent.futures as cf

        self.calls.append((fn.__name__, args))
        return cf.Future()


def test_fresh_install_compiles_each_estimator_kernel_in_its_own_task(monkeypatch):
    from velheal.healing import executor

    monkeypatch.setattr(executor, "estimators_cached", lambda: False)
    ex = _Recorder()
    first, later = executor.start_workers(ex, 2, estimators=True)
    assert ex.calls == [("warm_simulator", ()), ("warm_simulator", ()), ("warm_estimators", (("gpr",),)),
                        ("warm_estimators", (("nw",),))]
    assert (len(first), len(later)) == (2, 2)


def test_the_step_loop_is_compiled_by_one_process_while_another_holds_the_lock(monkeypatch, tmp_path):
    """With no build on disk the first process to take the lock compiles; one that finds it taken returns at
    once (False) without compiling, and one that finds a build loads it."""
    import fcntl

    from velheal.models import diskcache
    from velheal.sim import simulator

    compiled = []
    cached = {"now": False}
    monkeypatch.setattr(diskcache, "CACHE_ROOT", tmp_path)
    monkeypatch.setattr(simulator, "load_cached_kernel", lambda: cached["now"])
    monkeypatch.setattr(simulator, "warm_kernel", lambda: compiled.append(1))
    monkeypatch.setattr(simulator, "compile_notice", lambda stream=None: True)
    with open(tmp_path / "step-loop-compile.lock", "a+b") as held:
        fcntl.flock(held.fileno(), fcntl.LOCK_EX)
        assert simulator.load_or_compile_kernel() is False and compiled == []
    assert simulator.load_or_compile_kernel() is True and compiled == [1]
    cached["now"] = True
    assert simulator.load_or_compile_kernel() is True and compiled == [1]


def test_cached_kernels_are_not_warmed_again(monkeypatch):
    from velheal.healing import executor

    monkeypatch.setattr(executor, "estimators_cached", lambda: True)
    ex = _Recorder()
    _first, later = executor.start_workers(ex, 2, estimators=True)
    assert [name for name, _ in ex.calls] == ["warm_simulator", "warm_simulator"] and later == []


def test_warming_an_unknown_kernel_is_refused():
    import pytest
    from velheal.healing.executor import warm_estimators

    with pytest.raises(ValueError, match="kernels must be among nw, gpr, got svr"):
        warm_estimators(("svr",))


BLAS_THREADS = ("sorted({i['num_threads'] for i in __import__('threadpoolctl').threadpool_info() "
                "if i['user_api'] == 'blas'}) if __import__('numpy') else None")


def test_pool_workers_share_the_cores_among_their_blas_threads():
    """Each of a pool's workers gets its share of the cores for its BLAS and OpenMP threads (with all of them
    each, their spinning threads took each other's cores); numpy loaded after the worker started obeys it."""
    from velheal.healing.executor import process_pool, worker_threads

    with process_pool(2) as pool:
        threads = pool.submit(eval, BLAS_THREADS).result()
        variable = pool.submit(eval, "__import__('os').environ.get('OMP_NUM_THREADS')").result()
    share = worker_threads(2)
    assert threads == [share] and variable == str(share)
    assert worker_threads(1) >= share >= 1


def test_a_users_thread_settings_are_left_to_the_pools_workers(monkeypatch):
    from velheal.healing.executor import process_pool

    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with process_pool(1) as pool:
        assert pool.submit(eval, "__import__('os').environ.get('OMP_NUM_THREADS')").result() is None
        assert pool.submit(eval, BLAS_THREADS).result() == [1]
