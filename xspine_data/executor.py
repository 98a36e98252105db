"""Where units of work run: in this process, on a local process pool, or on a Dask cluster.

The runner only needs ``map_unordered(fn, tasks)``: it yields ``(index,
outcome)`` as tasks finish, where ``outcome`` is whatever ``fn`` returned.
Task functions catch their own errors and return them as values, so a
failing unit never takes the pool down; a worker that dies (killed, out of
memory) is reported per task.

Tasks carry paths and params only (never arrays or models), write their own
objects under content-addressed keys (a retried or duplicated task finds its
key published and writes nothing) and return manifest rows; the driver alone
writes manifests. So any backend may retry or duplicate a task.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing as mp
import os
import signal
import threading
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

from .errors import SchedulerError
from .threads import THREAD_VARS, cap_threads


class Executor(Protocol):
    workers: int

    def map_unordered(
        self, fn: Callable[..., Any], tasks: Sequence[tuple], groups: Sequence[str] | None = None
    ) -> Iterator[tuple[int, Any]]:
        """``groups[i]`` names task i's group (its subject): a hint to run a group on one worker."""
        ...


class SerialExecutor:
    """Runs tasks one after another in this process (``--workers 1``), its thread pools
    capped at ``XSPINE_THREADS`` (``threads.cap_threads``) like every other process."""

    workers = 1

    def map_unordered(self, fn, tasks, groups=None):
        cap_threads()
        for i, args in enumerate(tasks):
            yield i, fn(*args)


def _limit_threads() -> None:
    # Each worker is one unit of parallelism; BLAS/OpenMP threads on top would oversubscribe the cores.
    for var in THREAD_VARS:
        os.environ[var] = "1"


class LocalPoolExecutor:
    """A pool of ``workers`` spawned processes on this machine.

    When a worker dies (killed, out of memory), the pool breaks and every
    unfinished task with it; those tasks are then run again one per fresh
    single-worker pool, so only the task that kills its worker is reported.
    """

    def __init__(self, workers: int):
        self.workers = workers

    def map_unordered(self, fn, tasks, groups=None):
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
        pool = cf.ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_limit_threads
        )
        try:
            futures = {pool.submit(fn, *tasks[i]): i for i in indices}
            for fut in cf.as_completed(futures):
                try:
                    result = fut.result()
                except cf.process.BrokenProcessPool:
                    return
                yield futures[fut], result
        except BaseException:  # interrupted (a signal, Ctrl-C): stop the workers rather than wait for their tasks
            _terminate_workers(pool)
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _terminate_workers(pool: cf.ProcessPoolExecutor) -> None:
    """Terminate a pool's worker processes, so that an interrupted build leaves none computing.

    concurrent.futures has no public way to do this before Python 3.14
    (``terminate_workers``); its ``_processes`` map is what that method uses.
    A task that dies this way has published nothing: objects appear by rename
    or marker only once complete."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            proc.terminate()
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            proc.join(timeout=5)


class Interrupted(KeyboardInterrupt):
    """A build stopped by a signal (SIGINT, SIGTERM, SIGHUP); ``signum`` names it."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """While inside, SIGTERM and SIGHUP (and SIGINT) raise ``Interrupted`` in the main thread, as
    Ctrl-C raises KeyboardInterrupt: the build unwinds, its pool's workers are terminated, its lock
    is released and the process exits. Without this SIGTERM kills the driver at once and leaves its
    workers and multiprocessing's resource tracker running. Elsewhere than the main thread: no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Interrupted(signum)

    names = [s for s in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, s)]
    old = {s: signal.signal(getattr(signal, s), handler) for s in names}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(getattr(signal, s), h)


def make_executor(workers: int | None, n_tasks: int) -> Executor:
    """Serial for one worker or one task, else a local pool (default: one worker per core)."""
    n = workers or os.cpu_count() or 1
    n = max(1, min(n, n_tasks))
    return SerialExecutor() if n == 1 else LocalPoolExecutor(n)


def limit_task_threads() -> None:
    """One thread per task for numba, torch and BLAS, set inside a running worker.

    A Dask worker runs ``nthreads`` tasks at once in one process, and its
    environment was fixed when it started, so the pool's environment
    variables are not enough there."""
    cap_threads(1)


def _dask_task(fn, anchor, *args):
    limit_task_threads()
    return fn(*args)


def _anchor(group: str) -> str:
    return group


def _outcome(fut) -> dict | None:
    """A finished Dask future's result, released; None if Dask gave up on it (KilledWorker)."""
    from distributed.scheduler import KilledWorker

    try:
        return fut.result()
    except KilledWorker:
        return None
    except Exception as e:  # fn never raises; this is the cluster (lost scheduler, unpicklable result)
        return {"error": f"Dask task failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"}
    finally:
        fut.release()


def check_scheduler(address: str | None, workers: int | None = None) -> None:
    """Refuse a malformed ``--scheduler`` (or one given with ``--workers``) before any work."""
    if address is None:
        return
    if workers is not None:
        raise SchedulerError(
            "Expected a worker count or a scheduler, not both (a cluster has its own workers).", option="scheduler"
        )
    if address.startswith("local:"):
        n = address.split(":", 1)[1]
        if not n.isdigit() or int(n) < 1:
            raise SchedulerError(
                f"Expected a scheduler local:N with N >= 1 workers. Got {address!r}.", option="scheduler"
            )
        return
    scheme, _, rest = address.partition("://")
    host, _, port = rest.rpartition(":")
    if scheme not in ("tcp", "tls", "ucx") or not host or not port.isdigit():
        raise SchedulerError(f"Expected a scheduler tcp://HOST:PORT or local:N. Got {address!r}.", option="scheduler")


class DaskExecutor:
    """Tasks on a Dask cluster: ``tcp://HOST:PORT`` (a running scheduler) or
    ``local:N`` (a LocalCluster of N single-threaded worker processes).

    The workers must see the store root and the manifest's input files at
    the same paths (a shared file system or an object-store URL). Tasks of
    one group (a subject) depend on one anchor task and so tend to run on
    its worker, where one subject's episodes share its CT layout; idle
    workers still steal. (With fewer than 5 groups Dask schedules such
    tasks as root tasks, ignoring the anchor: little is lost there.) A task whose worker dies is
    retried by Dask on another worker (``distributed``'s
    ``allowed-failures``, 3 by default) and then reported as failed. Tasks
    already running cannot be interrupted: if the build stops early, the
    pending ones are cancelled and the running ones finish on their own
    (harmless: their writes are attempts that only a marker publishes).
    """

    def __init__(self, address: str):
        check_scheduler(address)
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise SchedulerError(
                f"Scheduler {address} needs Dask: pip install 'xspine[dask]'", option="scheduler"
            ) from None
        self.address, self._cluster, self.client = address, None, None
        try:
            if address.startswith("local:"):
                env = {v: "1" for v in THREAD_VARS}
                self._cluster = LocalCluster(
                    n_workers=int(address.split(":", 1)[1]),
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    env=env,
                )
                self.client = Client(self._cluster)
            else:
                try:
                    self.client = Client(address, timeout="30s")
                except OSError as e:
                    raise SchedulerError(f"Could not reach the Dask scheduler at {address}: {e}") from None
            self.workers = max(1, sum(self.client.nthreads().values()))
        except BaseException:
            self.close()
            raise

    def map_unordered(self, fn, tasks, groups: Sequence[str] | None = None):
        from distributed import as_completed

        # a group's tasks depend on one tiny anchor task, and Dask runs a task
        # where its inputs are: so a group stays on one worker unless others
        # idle (they steal), and a lost worker only moves the anchor
        anchors: dict[str, Any] = {}
        futures = {}
        for i, args in enumerate(tasks):
            group = groups[i] if groups is not None else str(i)
            if group not in anchors:
                anchors[group] = self.client.submit(
                    _anchor, group, pure=False, key=f"xspine-group-{uuid.uuid4().hex[:8]}"
                )
            fut = self.client.submit(
                _dask_task,
                fn,
                anchors[group],
                *args,
                pure=False,
                priority=len(tasks) - i,
                key=f"xspine-unit-{i}-{uuid.uuid4().hex[:8]}",
            )
            futures[fut] = i
        killed = []
        try:
            for fut in as_completed(futures):
                out = _outcome(fut)
                if out is None:
                    # Dask blames every task of a dying worker, so a group's healthy units share the
                    # blame of the one that kills it: each is retried alone below
                    killed.append(futures[fut])
                else:
                    yield futures[fut], out
            for i in sorted(killed):  # one at a time, no anchor: only a unit that kills its worker alone fails
                alone = self.client.submit(
                    _dask_task, fn, None, *tasks[i], pure=False, key=f"xspine-alone-{i}-{uuid.uuid4().hex[:8]}"
                )
                futures[alone] = i
                yield i, _outcome(alone) or {"error": "worker process died on every try (killed or out of memory)"}
        finally:
            pending = [f for f in futures if not f.done()]
            if pending:  # the build stopped early (an error, Ctrl-C): run nothing more
                with contextlib.suppress(Exception):
                    self.client.cancel(pending, force=True)
            anchors.clear()

    def close(self) -> None:
        try:
            if self.client is not None:
                self.client.close()
        finally:
            if self._cluster is not None:
                self._cluster.close()


@contextlib.contextmanager
def executors(workers: int | None = None, scheduler: str | None = None) -> Iterator[Callable[[int], Executor]]:
    """For one build: ``get(n_tasks)`` gives the executor for a stage's tasks.

    Without a scheduler it is ``make_executor``; with one, the same Dask
    client serves every stage and is closed at the end."""
    check_scheduler(scheduler, workers)
    if scheduler is None:
        yield lambda n: make_executor(workers, n)
        return
    dask = DaskExecutor(scheduler)
    try:
        yield lambda n: dask
    finally:
        dask.close()
