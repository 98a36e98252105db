"""Executors: a worker that dies fails only its own task."""

import os

import pytest

from xspine_data.executor import LocalPoolExecutor, SerialExecutor


def _task(x):
    if x == 3:
        os._exit(9)  # the worker dies, as under the OOM killer
    return x * x


def test_dead_worker_fails_only_its_task():
    out = dict(LocalPoolExecutor(2).map_unordered(_task, [(i,) for i in range(6)]))
    assert set(out) == set(range(6))
    assert "worker process died" in out[3]["error"]
    assert {i: out[i] for i in range(6) if i != 3} == {0: 0, 1: 1, 2: 4, 4: 16, 5: 25}


def test_serial_keeps_order():
    assert list(SerialExecutor().map_unordered(lambda x: x + 1, [(1,), (2,)])) == [(0, 2), (1, 3)]


def _probe(x):
    import numba
    from threadpoolctl import threadpool_info

    if x == 0:
        os._exit(9)
    blas = {i["internal_api"]: i["num_threads"] for i in threadpool_info()}
    return {"numba": numba.get_num_threads(), "blas": blas, "x": x}


def test_dask_workers_run_one_thread_per_task_and_a_dying_unit_fails_alone():
    """Six subjects of two units (enough groups that Dask keeps each on its anchor's
    worker); unit 0 kills its worker every time, its sibling unit 1 must still succeed."""
    pytest.importorskip("distributed")
    from xspine_data.executor import DaskExecutor

    ex = DaskExecutor("local:2")
    try:
        assert ex.workers == 2
        out = dict(ex.map_unordered(_probe, [(i,) for i in range(12)], groups=[f"s{i // 2}" for i in range(12)]))
    finally:
        ex.close()
    assert set(out) == set(range(12))
    assert "worker process died on every try" in out[0]["error"]  # retried by Dask, then reported
    for i in range(1, 12):
        assert out[i]["x"] == i and out[i]["numba"] == 1 and all(n == 1 for n in out[i]["blas"].values()), out[i]
