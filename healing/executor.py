"""Where sweep batches run: a ``concurrent.futures`` executor, local processes or a Dask distributed cluster.

``open_executor(workers, scheduler)`` yields an object with the ``concurrent.futures.Executor`` interface:

* ``scheduler=None``: a local ``ProcessPoolExecutor(workers)`` (spawned processes: the parent may hold
  threads of casadi, tqdm or a Dask client, which forking would copy half-way);
* ``scheduler`` an address (``tcp://host:8786``, or a ``LocalCluster``'s ``scheduler_address``) or an existing
  ``distributed.Client``: that cluster's ``Client.get_executor()``. A client made here is closed on exit.

``run_all(executor, fn, payloads, on_result)`` submits every payload and hands each result (or the exception
raised) to ``on_result`` in completion order.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any


@contextmanager
def open_executor(workers: int = 2, scheduler: Any = None) -> Iterator[cf.Executor]:
    """A ``concurrent.futures``-style executor: local processes, or a Dask cluster when ``scheduler`` is given."""
    if scheduler is None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as ex:
            yield ex
        return
    from distributed import Client

    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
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


__all__ = ["open_executor", "run_all"]
