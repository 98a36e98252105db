"""A build stopped by SIGTERM or SIGINT stops its workers, releases its lock and keeps what it published."""

import os
import signal
import subprocess
import sys
import time

import psutil
import pytest
from helpers import TINY_MANIFEST, TINY_PIPELINE

from xspine_data.pipeline import store_status
from xspine_data.store import Store


def _children_computing(proc: psutil.Process, n: int, timeout: float = 120.0) -> list[psutil.Process]:
    """Wait until ``proc`` has ``n`` worker processes (the pool), then a moment for them to start a task."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        kids = [k for k in proc.children(recursive=True) if "resource_tracker" not in " ".join(k.cmdline())]
        if len(kids) >= n:
            time.sleep(1.0)
            return proc.children(recursive=True)  # the resource tracker too: it must go as well
        time.sleep(0.1)
    pytest.fail(f"the build started no {n} workers in {timeout:.0f} s")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_the_workers_and_the_build(tmp_path, sig):
    store = tmp_path / "s"
    env = dict(os.environ, XSPINE_THREADS="1")
    cmd = [sys.executable, "-m", "xspine_data.cli", "build", "--manifest", str(TINY_MANIFEST)]
    cmd += ["--pipeline", str(TINY_PIPELINE), "--store", str(store), "--workers", "2", "--until", "ssm"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    kids = _children_computing(psutil.Process(p.pid), 2)
    p.send_signal(sig)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 128 + sig, (p.returncode, err)
    assert "interrupted" in err and "Traceback" not in err, err
    assert "leaked semaphore" not in err, err
    gone, alive = psutil.wait_procs(kids, timeout=15)
    assert not alive, [k.cmdline() for k in alive]
    st = Store(store)
    with st.lock(0.0):  # released
        pass
    # what was published is kept and shown; the next build takes it up
    status = store_status(st)
    assert sum(status["untabled"].values()) == sum(status["objects"].values())
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 0, again.stderr
    assert store_status(st)["untabled"] == {}
