"""Where sweep batches run: a ``concurrent.futures`` executor, local processes or a Dask distributed cluster.

``open_executor(workers, scheduler)`` yields an object with the ``concurrent.futures.Executor`` interface:

* ``scheduler=None``: :func:`process_pool` — the product's one process-pool policy, used by every pool it
  opens: processes forked from a fork server (:func:`start_fork_server`, which may have imported the
  simulator for them), each of which ends as soon as its parent does, however the parent ends (``kill -9``
  included: a thread in each worker waits on the parent's sentinel, and the server ends with its last client);
* ``scheduler`` an address (``tcp://host:8786``, ``tls://...``, or a ``LocalCluster``'s ``scheduler_address``)
  or an existing ``distributed.Client``: that cluster's ``Client.get_executor()``. A client made here is closed
  on exit; a scheduler that does not answer within ``connect_timeout_s`` raises :class:`SchedulerError`.
  Dask ships tasks and results as pickles: whoever runs the scheduler or a worker runs code in this process
  and sees the data, so connect only to a cluster you trust, over ``tls://`` with Dask's security settings
  (``distributed.comm.tls.*`` in the Dask configuration or the ``DASK_DISTRIBUTED__COMM__TLS__...`` variables).

``run_all(executor, fn, payloads, on_result)`` submits every payload and hands each result (or the exception
raised) to ``on_result`` in completion order.
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import gc
import multiprocessing
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

CONNECT_TIMEOUT_S = 3.0  # a reachable scheduler answers in well under a second; the whole command stays < 10 s


class SchedulerError(RuntimeError):
    """The Dask scheduler could not be reached (exit 1: not bad input, nothing was written)."""


def _end_with_parent() -> None:
    """Worker initializer: a daemon thread that ends this process when its parent process ends; and a quick
    exit (``gc.freeze`` at exit: the interpreter's last collections then skip every object, which in a worker
    that imported numba, MuJoCo and pandas took 0.3-0.5 s of each worker's way out, measured)."""
    atexit.register(gc.freeze)
    parent = multiprocessing.parent_process()
    if parent is None:
        return

    def watch() -> None:
        from multiprocessing.connection import wait

        wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="end-with-parent", daemon=True).start()


THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def worker_threads(workers: int) -> int:
    """The OpenMP and BLAS threads each of ``workers`` processes gets: this machine's cores shared out, at least
    one (as joblib's loky does)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(1, workers))


def _start_worker(threads: int, environ: dict[str, str]) -> None:
    """Worker initializer: the environment of the pool's creator (``environ``, taken when the pool was made;
    a worker forked from the fork server would otherwise have the server's, from when it started); its OpenMP
    and BLAS libraries get ``threads`` threads unless the user set them: with every worker's library using every
    core, the threads that spin between short parallel loops took the other workers' cores (measured in the
    demo's comparisons: 35.0 -> 33 s, the same metrics). A user's setting is given to the libraries the server
    loaded before it was made (they read the server's environment). Then :func:`_end_with_parent`."""
    from threadpoolctl import threadpool_info, threadpool_limits

    os.environ.clear()
    os.environ.update(environ)
    if not any(v in os.environ for v in THREAD_VARIABLES):
        for v in THREAD_VARIABLES:  # the libraries this worker loads next read them
            os.environ[v] = str(threads)
        # and those it has loaded, unless they have that many: in a forked process the call restarts OpenBLAS's
        # threads, which spin for 0.1 s of CPU (measured) beside the work
        if any(lib.get("num_threads") != threads for lib in threadpool_info()):
            threadpool_limits(limits=threads)
    else:
        for api, variables in (("blas", ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")),
                               ("openmp", ("OMP_NUM_THREADS",))):
            n = next((int(os.environ[v]) for v in variables if os.environ.get(v, "").strip().isdigit()), None)
            if n:
                threadpool_limits(limits=n, user_api=api)
    _end_with_parent()


SIMULATOR_PRELOAD = ("velheal.healing.preload",)  # the simulator's and the sweep's modules, its loop loaded
_FORK_SERVER: dict[str, tuple[str, ...] | None] = {"preload": None}  # this process's server: what it preloads
START_METHOD = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


def start_fork_server(preload: Sequence[str] = ()) -> None:
    """Start this process's fork server, from which every worker of :func:`process_pool` is forked; it returns
    at once. The server imports ``preload`` once (:data:`SIMULATOR_PRELOAD`: 1.2 s of CPU) while the caller
    goes on importing and preparing, so that each worker starts with them instead of importing them itself
    (measured: the default sweep 5.25 -> 4.85 s, 9.9 -> 9.2 CPU s; benchmarks/results/bench_sim.md). A server
    already running keeps what it has: the first call of a process decides (the command line's, for its
    command). Where there is no fork server (Windows), nothing: the pools spawn their workers."""
    if START_METHOD != "forkserver":
        return
    from multiprocessing import forkserver

    if _FORK_SERVER["preload"] is None:
        multiprocessing.get_context("forkserver").set_forkserver_preload(list(preload))
        _FORK_SERVER["preload"] = tuple(preload)
    forkserver.ensure_running()


def process_pool(workers: int) -> cf.ProcessPoolExecutor:
    """The product's local process pool: ``workers`` processes forked from this process's fork server
    (:func:`start_fork_server`; started here with nothing preloaded if it is not running), that end with their
    parent, each with its share of the cores for its OpenMP and BLAS threads (:func:`worker_threads`). A fork
    server, not a fork of the caller: the caller may hold threads (casadi's, tqdm's, a Dask client's) that a fork
    would copy half-way; the server holds none."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    start_fork_server()
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(START_METHOD),
                                  initializer=_start_worker, initargs=(worker_threads(workers), dict(os.environ)))


WARM_LOG = "lat1_dlc_85kph_dry_noisy"  # a shipped log: the estimators' warm-up store and samples


def warm_simulator() -> None:
    """Worker start-up while the parent prepares its work: the simulator imported and its step loop loaded from
    numba's disk cache, or compiled there by the first worker that finds none while the others go on to other
    start-up work (``simulator.load_or_compile_kernel``)."""
    from velheal.sim import simulator as S

    S.load_or_compile_kernel()
    gc.freeze()  # what the imports made lives as long as the worker: the collector no longer scans it


def estimators_cached() -> bool | None:
    """Whether numba holds builds on disk of the estimators' compiled kernels (NW, GPR, their selection, the
    fused filter) for the current source; None: another numba's cache layout (unknown)."""
    from velheal.estimator import fused, gpr, nw, selection

    try:
        return all(bool(f._cache._cache_file._load_index()) for f in
                   (nw.nw_tree_step, gpr.gpr_tree_step, selection._tree_query, selection._build_tree,
                    fused._predict))
    except Exception:  # another numba's cache layout, or a damaged index: say nothing rather than guess
        return None


KERNELS = ("nw", "gpr")  # the estimators' kernels, each warmed by its own task (:func:`warm_estimators`)


def warm_estimators(kernels: Sequence[str] = KERNELS) -> None:
    """Compile (and cache on disk) every kernel a comparison runs with ``kernels``: the kernel estimator and the
    fused filter on it, for vx and vy, and (with NW) the selection queries of the figures, on a small store of
    a shipped log. Run in a worker of a pool that has other work, a later comparison's processes load them
    instead of each compiling the same (measured in the demo: 46 s, paid by the first estimate). One task per
    kernel lets two workers share the compiling (GPR's 21 s of it, NW's and the filter's 14 s), instead of one
    compiling while the other waits (measured: the base library's step 47 -> 38 s on a fresh install)."""
    from velheal.estimator import KernelEstimator, ReferenceStore
    from velheal.estimator.fused import FusedEstimator
    from velheal.models.logio import LOG_COLUMNS, data_root, read_log

    from .constants import vehicle_constants

    unknown = sorted(set(kernels) - set(KERNELS))
    if unknown:
        raise ValueError(f"kernels must be among {', '.join(KERNELS)}, got {', '.join(unknown)}")
    test = read_log(data_root() / "logs" / f"{WARM_LOG}.parquet", require=LOG_COLUMNS)
    vehicle = vehicle_constants(test.vehicle)
    store = ReferenceStore.build([test.frame], vehicle)
    probe = test.frame.iloc[:8].reset_index(drop=True)
    for target in ("vx", "vy"):
        for method in kernels:
            est = KernelEstimator(target, method).fit(store)
            est.predict(probe, vehicle)
            if method == "nw":  # the figures' queries from Python: one build, whichever kernel drew them
                z = est.selector_.Z[0]
                est.selector_.select(z, est.selection.k_min, est.selection.k_max)
                est.selector_.neighbours(z, est.gpr.n_neighbours, est.selection.k_max)
            FusedEstimator(method).fit(store).predict(probe, vehicle, target=target,
                                                      axle_stiffness_n_per_rad=test.vehicle.axle_cornering_stiffness)


def start_workers(ex: cf.Executor, workers: int, *, estimators: bool = False) -> tuple[list[cf.Future], list[cf.Future]]:
    """Start-up work for a fresh local pool of ``workers`` processes while the parent prepares the batches: each
    worker loads the simulator's step loop (:func:`warm_simulator`); with no compiled loop on disk the first
    compiles it (and says so, once) and the others do not compile the same. This process never imports the
    simulator for it (numba and MuJoCo: 0.3 s). ``estimators``: with no compiled estimator kernels on disk,
    the other workers compile those meanwhile, one task per kernel (:func:`warm_estimators`; with two workers
    the one that compiled the step loop takes NW's next). Returns the futures to wait for before submitting
    simulations, and those that may finish later."""
    first = [ex.submit(warm_simulator) for _ in range(max(1, workers))]
    later = ([ex.submit(warm_estimators, (kernel,)) for kernel in ("gpr", "nw")]  # the longer first
             if estimators and workers > 1 and estimators_cached() is False else [])
    return first, later


def connect(scheduler: str, timeout_s: float = CONNECT_TIMEOUT_S):
    """A ``distributed.Client`` of the scheduler at ``scheduler``, or :class:`SchedulerError` within about
    ``timeout_s`` seconds (Dask's own default waits 30 s, then raises from deep inside its event loop)."""
    from distributed import Client

    try:
        return Client(scheduler, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise SchedulerError(f"Dask scheduler {scheduler}: cannot connect within {timeout_s:g} s "
                             f"({type(exc).__name__})") from None


@contextmanager
def open_executor(workers: int = 2, scheduler: Any = None) -> Iterator[cf.Executor]:
    """A ``concurrent.futures``-style executor: local processes (:func:`process_pool`), or a Dask cluster when
    ``scheduler`` is given."""
    if scheduler is None:
        with process_pool(workers) as ex:
            yield ex
        return
    from distributed import Client

    own = not isinstance(scheduler, Client)
    client = connect(scheduler) if own else scheduler
    try:
        yield client.get_executor(pure=False)
    finally:
        if own:
            client.close()


def run_all(executor: cf.Executor, fn: Callable, payloads: Sequence[tuple],
            on_result: Callable[[int, Any, BaseException | None], None]) -> None:
    """Run ``fn(*payload)`` for every payload; call ``on_result(index, result, error)`` as each one finishes."""
    futures = {executor.submit(fn, *p): i for i, p in enumerate(payloads)}
    for fut in cf.as_completed(futures):
        i = futures[fut]
        try:
            result = fut.result()
        except Exception as exc:  # a worker that died or raised: reported, the other batches go on
            on_result(i, None, exc)
        else:
            on_result(i, result, None)


__all__ = [
    "SIMULATOR_PRELOAD",
    "SchedulerError",
    "connect",
    "estimators_cached",
    "open_executor",
    "process_pool",
    "run_all",
    "start_fork_server",
    "start_workers",
    "warm_estimators",
    "warm_simulator",
]
