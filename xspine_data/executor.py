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
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ[var] = "1"


class LocalPoolExecutor:
    """A pool of ``workers`` spawned processes on this machine.

    When a worker dies (killed, out of memory), the pool breaks and every
    unfinished task with it; those tasks are then run again one per fresh
    single-worker pool, so only the task that kills its worker is reported.
    """

    def __init__(self, workers: int):
        self.workers = workers

    def map_unordered(self, fn, tasks):
        done: set[int] = set()
        for i, out in self._run(fn, tasks, range(len(tasks)), self.workers):
            done.add(i)
            yield i, out
        for i in range(len(tasks)):
            if i not in done:
                got = list(self._run(fn, tasks, [i], 1))
                yield i, got[0][1] if got else {"error": "worker process died (killed or out of memory)"}

    @staticmethod
    def _run(fn, tasks, indices, workers):
        """Yield (index, result) until all are done or the pool breaks."""
        # spawn, not fork: the parent may hold threads (zarr's event loop) that fork would copy half-alive
        pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_limit_threads)
        try:
            futures = {pool.submit(fn, *tasks[i]): i for i in indices}
            for fut in cf.as_completed(futures):
                try:
                    result = fut.result()
                except cf.process.BrokenProcessPool:
                    return
                yield futures[fut], result
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def make_executor(workers: int | None, n_tasks: int) -> Executor:
    """Serial for one worker or one task, else a local pool (default: one worker per core)."""
    n = workers or os.cpu_count() or 1
    n = max(1, min(n, n_tasks))
    return SerialExecutor() if n == 1 else LocalPoolExecutor(n)
