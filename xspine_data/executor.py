"""Where units of work run: in this process, or on a local process pool.

The runner only needs ``map_unordered(fn, tasks)``: it yields ``(index,
outcome)`` as tasks finish, where ``outcome`` is whatever ``fn`` returned.
Task functions catch their own errors and return them as values, so a
failing unit never takes the pool down; a worker that dies (killed, out of
memory) is reported per task. A cluster backend implements the same method.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from typing import Any, Callable, Iterator, Protocol, Sequence


class Executor(Protocol):
    workers: int

    def map_unordered(self, fn: Callable[..., Any], tasks: Sequence[tuple]) -> Iterator[tuple[int, Any]]: ...


class SerialExecutor:
    """Runs tasks one after another in this process (``--workers 1``)."""

    workers = 1

    def map_unordered(self, fn, tasks):
        for i, args in enumerate(tasks):
            yield i, fn(*args)


def _limit_threads() -> None:
    # Each worker is one unit of parallelism; BLAS/OpenMP threads on top would oversubscribe the cores.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        os.environ[var] = "1"


class LocalPoolExecutor:
    """A pool of ``workers`` spawned processes on this machine."""

    def __init__(self, workers: int):
        self.workers = workers

    def map_unordered(self, fn, tasks):
        # spawn, not fork: the parent may hold threads (zarr's event loop) that fork would copy half-alive
        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_limit_threads) as pool:
            futures = {pool.submit(fn, *args): i for i, args in enumerate(tasks)}
            for fut in cf.as_completed(futures):
                i = futures[fut]
                try:
                    yield i, fut.result()
                except cf.process.BrokenProcessPool:
                    yield i, {"error": "worker process died (killed or out of memory)"}


def make_executor(workers: int | None, n_tasks: int) -> Executor:
    """Serial for one worker or one task, else a local pool (default: one worker per core)."""
    n = workers or os.cpu_count() or 1
    n = max(1, min(n, n_tasks))
    return SerialExecutor() if n == 1 else LocalPoolExecutor(n)
