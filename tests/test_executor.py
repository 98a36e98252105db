"""Executors: a worker that dies fails only its own task."""

import os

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
