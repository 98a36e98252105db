"""Thread pools, capped once per process.

torch, numba and the BLAS/OpenMP libraries each start a pool of one thread
per core by default. On a machine that runs anything else (a second
process, a loader worker, a build), those pools oversubscribe the cores and
spin: rollouts and training were measured 6-15x slower here. xspine's
parallelism is by processes (build workers, Dask workers, data-loader
workers), so each process gets ``XSPINE_THREADS`` threads, 1 unless the
environment says otherwise. On a machine given to one job, set
``XSPINE_THREADS`` to its core count.
"""

from __future__ import annotations

import os
import sys

ENV = "XSPINE_THREADS"
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS")


def threads_wanted() -> int:
    """``XSPINE_THREADS`` (a whole number >= 1), else 1."""
    raw = os.environ.get(ENV, "1")
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        from .errors import ConfigError

        raise ConfigError(f"Expected {ENV} to be a whole number >= 1. Got {raw!r} instead.")
    return n


def cap_threads(n: int | None = None) -> int:
    """Cap this process's torch (if imported), numba and BLAS/OpenMP pools at ``n``
    (default ``threads_wanted()``); child processes inherit the cap. Returns ``n``."""
    n = n or threads_wanted()
    for var in THREAD_VARS:  # for processes started from here, and libraries not loaded yet
        if var != "NUMBA_NUM_THREADS":  # numba refuses a new value once its pool runs: set_num_threads below
            os.environ[var] = str(n)
    import numba
    from threadpoolctl import threadpool_limits

    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))  # per calling thread
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    threadpool_limits(n)
    return n
