"""Thread pools are capped once per process, serial builds included."""

import numba
import pytest
import torch

from xspine_data.errors import ConfigError
from xspine_data.executor import SerialExecutor
from xspine_data.threads import cap_threads, threads_wanted


def test_serial_executor_caps_torch_numba_and_blas(monkeypatch):
    from threadpoolctl import threadpool_info

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        monkeypatch.setenv("XSPINE_THREADS", "1")
        out = list(SerialExecutor().map_unordered(lambda: (torch.get_num_threads(), numba.get_num_threads()), [()]))
        assert out == [(0, (1, 1))]
        assert all(p["num_threads"] == 1 for p in threadpool_info())
    finally:
        torch.set_num_threads(before)
        cap_threads(max(1, numba.config.NUMBA_NUM_THREADS))


def test_threads_setting_is_checked(monkeypatch):
    monkeypatch.setenv("XSPINE_THREADS", "0")
    with pytest.raises(ConfigError, match="XSPINE_THREADS"):
        threads_wanted()
    monkeypatch.setenv("XSPINE_THREADS", "3")
    assert threads_wanted() == 3
