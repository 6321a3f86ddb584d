"""Where sweep batches run: a ``concurrent.futures`` executor, local processes or a Dask distributed cluster.

``open_executor(workers, scheduler)`` yields an object with the ``concurrent.futures.Executor`` interface:

* ``scheduler=None``: :func:`process_pool` — the product's one process-pool policy, used by every pool it
  opens: spawned processes (the parent may hold threads of casadi, tqdm or a Dask client, which forking would
  copy half-way), each of which ends as soon as its parent does, however the parent ends (``kill -9``
  included: a thread in each worker waits on the parent's sentinel);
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
import importlib
import multiprocessing
import os
import threading
import warnings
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


def process_pool(workers: int) -> cf.ProcessPoolExecutor:
    """The product's local process pool: ``workers`` spawned processes that end with their parent."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_end_with_parent)


def connect(scheduler: str, timeout_s: float = CONNECT_TIMEOUT_S):
    """A ``distributed.Client`` of the scheduler at ``scheduler``, or :class:`SchedulerError` within about
    ``timeout_s`` seconds (Dask's own default waits 30 s, then raises from deep inside its event loop)."""
    from distributed import Client

    try:
        return Client(scheduler, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise SchedulerError(f"Dask scheduler {scheduler}: cannot connect within {timeout_s:g} s "
                             f"({type(exc).__name__})") from None


def _preload(modules: tuple[str, ...]) -> None:
    """Worker start-up task: import ``modules`` and freeze what they made for the collector (``gc.freeze``)."""
    for name in modules:
        importlib.import_module(name)
    gc.freeze()


def _report_preload(future: cf.Future) -> None:
    if not future.cancelled() and future.exception() is not None:
        warnings.warn(f"a worker could not preload its modules: {future.exception()!r}", stacklevel=1)


@contextmanager
def open_executor(workers: int = 2, scheduler: Any = None, preload: Sequence[str] = ()) -> Iterator[cf.Executor]:
    """A ``concurrent.futures``-style executor: local processes, or a Dask cluster when ``scheduler`` is given.

    ``preload``: modules each local worker imports at once, so that the workers start (1.3 s of CPU each for the
    simulator's modules and numba's cache, measured) while the caller is still importing and preparing."""
    if scheduler is None:
        with process_pool(workers) as ex:
            for _ in range(workers if preload else 0):
                ex.submit(_preload, tuple(preload)).add_done_callback(_report_preload)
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


__all__ = ["SchedulerError", "connect", "open_executor", "process_pool", "run_all"]
