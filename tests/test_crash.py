"""Crash consistency and concurrency: a build killed with SIGKILL, two builds on one store, readers during a build."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import TINY_MANIFEST, TINY_PIPELINE, write_manifest

from xspine_data.dataset import Episodes
from xspine_data.errors import StoreLockedError
from xspine_data.pipeline import build, gc, verify
from xspine_data.store import Store

CLI = [sys.executable, "-c", "from xspine_data.cli import main; main()"]
TWO_LEVELS = "phantom:seed=11,levels=L1-L2,inplane=1.2,slice=2.5"


def _cli_build(manifest, store, *extra) -> subprocess.Popen:
    cmd = [*CLI, "build", "-m", str(manifest), "-p", str(TINY_PIPELINE), "-s", str(store), "-j", "1", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for(cond, proc: subprocess.Popen, timeout: float = 180.0, what: str = "") -> None:
    t0 = time.monotonic()
    while not cond():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the build ended (rc {proc.returncode}) before {what}: {err[-2000:]}")
        if time.monotonic() - t0 > timeout:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.005)


def _published(store: Path, stage: str) -> list[Path]:
    return [p for p in (store / "objects" / stage).glob("*/*.zarr") if not p.name.startswith(".tmp-")]


def _temporaries(store: Path) -> list[Path]:
    return list((store / "objects").glob("*/*/.tmp-*"))


def _rows_point_at_published_objects(store: Store) -> None:
    assert verify(store) == []  # every object hashes to its digest; no row points at a missing object
    for name in store.table_names():
        t = store.read_table(name)
        if "key" in t.column_names:
            stage = "import" if name in ("subjects", "vertebrae") else "plan" if name == "trajectories" else name
            assert all(store.has(stage, k) for k in t.column("key").to_pylist() if k)


def test_a_killed_build_loses_nothing_and_the_rerun_finishes_only_the_rest(tmp_path):
    manifest = write_manifest(tmp_path / "m.csv", [{"subject": "kill-01", "ct": TWO_LEVELS, "dataset": "tiny"}])
    store = tmp_path / "store"
    first = build(str(manifest), str(TINY_PIPELINE), str(store), workers=1, until="plan")
    assert first.ok
    before = {p.name: p.read_bytes() for p in (store / "manifests").iterdir()}

    proc = _cli_build(manifest, store)  # the full build: 4 episodes to write
    _wait_for(lambda: len(_published(store, "episodes")) >= 1, proc, what="the first episode was published")
    deadline = time.monotonic() + 2.0  # kill mid-write if we can: while an episode is being written
    while not _temporaries(store) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.001)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    done = len(_published(store, "episodes"))
    assert 1 <= done < 4

    st = Store(store)
    # the manifests are the last good build's, untouched, and consistent
    assert {p.name: p.read_bytes() for p in (store / "manifests").iterdir()} == before
    _rows_point_at_published_objects(st)

    rerun = build(str(manifest), str(TINY_PIPELINE), str(store), workers=1)
    assert rerun.ok
    eps = rerun.record["stages"]["episodes"]
    assert len(eps["reused"]) == done and len(eps["built"]) == 4 - done  # only the rest
    assert all(len(rerun.record["stages"][s]["built"]) == 0 for s in ("import", "ssm", "plan"))
    _rows_point_at_published_objects(st)
    assert len(Episodes(st)) == 4
    leftovers = [str(p) for p in _temporaries(store)]
    assert gc(st)["temporaries"] == []  # too young to be taken for a dead writer's
    removed = gc(st, grace_s=0)
    assert removed["objects"] == [] and sorted(removed["temporaries"]) == sorted(leftovers)
    assert _temporaries(store) == [] and verify(st) == []


def test_a_second_build_waits_or_stops_and_readers_read_during_a_build(tiny_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(tiny_store, store)
    rows = [dict(r) for r in __import__("csv").DictReader(open(TINY_MANIFEST))]
    manifest = write_manifest(tmp_path / "m.csv", rows + [{"subject": "new-01", "ct": TWO_LEVELS, "dataset": "tiny"}])
    st = Store(store)
    old = Episodes(st)
    reference = {eid: old.open(eid).images_at(0) for eid in old.ids}

    a = _cli_build(manifest, store)
    _wait_for(lambda: (store / "build.lock.owner").exists(), a, what="the build took the lock")
    with pytest.raises(StoreLockedError, match=f"locked by pid {a.pid} on "):
        build(str(manifest), str(TINY_PIPELINE), str(store), workers=1, wait_s=0.2)
    b = _cli_build(manifest, store, "--wait", "600")  # queues behind a
    reads = 0
    while a.poll() is None:  # a reader (training) keeps reading the published episodes
        eps = Episodes(st)
        for eid in old.ids:
            assert np.array_equal(eps.open(eid).images_at(0), reference[eid])
        reads += 1
    out_a, err_a = a.communicate()
    out_b, err_b = b.communicate(timeout=600)
    assert a.returncode == 0, err_a[-2000:]
    assert b.returncode == 0, err_b[-2000:]
    assert reads >= 1
    assert "episodes: 4 built" in out_a and "episodes: 0 built" in out_b  # b found everything a built
    _rows_point_at_published_objects(st)
    generations = {st.read_table(n).schema.metadata[b"xspine.generation"] for n in st.table_names()}
    assert len(generations) == 1  # one build's tables, never a mix
    assert len(Episodes(st)) == len(old) + 4
