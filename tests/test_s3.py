"""Object-store stores: a build into a local S3-compatible server (moto) with s3fs.

S3 has no rename: objects are published by content-addressed key plus a
``.complete`` marker, manifests last, and the build lock is a conditional put.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pyarrow as pa
import pytest
from helpers import TINY_PIPELINE, write_manifest

from xspine_data.dataset import Episodes
from xspine_data.errors import StoreError, StoreLockedError
from xspine_data.pipeline import build, gc, verify
from xspine_data.store import Store
from xspine_data.store.objects import ObjectRef, _owner

pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")

ONE_LEVEL = "phantom:seed=11,levels=L1,inplane=1.2,slice=2.5"


@pytest.fixture(scope="module")
def s3():
    """A moto S3 server on 127.0.0.1 (a free port), fsspec pointed at it; yields a bucket URL."""
    import fsspec
    import fsspec.config

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    names = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION", "FSSPEC_S3_ENDPOINT_URL")
    saved_env = {k: os.environ.get(k) for k in names}
    os.environ.update(AWS_ACCESS_KEY_ID="testing", AWS_SECRET_ACCESS_KEY="testing", AWS_DEFAULT_REGION="us-east-1")
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    os.environ["FSSPEC_S3_ENDPOINT_URL"] = f"http://{host}:{port}"  # for worker and writer processes
    saved_conf = fsspec.config.conf.get("s3")
    fsspec.config.conf["s3"] = {"endpoint_url": f"http://{host}:{port}"}
    fsspec.filesystem("s3").mkdir("xspine-test")
    yield "s3://xspine-test"
    server.stop()
    if saved_conf is None:
        fsspec.config.conf.pop("s3", None)
    else:
        fsspec.config.conf["s3"] = saved_conf
    for k, v in saved_env.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _digests(store: Store) -> dict[str, str]:
    return {f"{r.stage}/{r.key}": store.read_meta(r.stage, r.key)["digest"] for r in store.iter_objects()}


def test_build_into_s3_verifies_and_reads_back_like_a_local_build(s3, tmp_path):
    manifest = write_manifest(tmp_path / "m.csv", [{"subject": "s3-01", "ct": ONE_LEVEL, "dataset": "tiny"}])
    url = f"{s3}/store"
    remote = build(
        str(manifest), str(TINY_PIPELINE), url, workers=2
    )  # worker processes publish, the driver plans and writes tables
    assert remote.ok, remote.record
    local = build(str(manifest), str(TINY_PIPELINE), str(tmp_path / "local"), workers=1)
    st = Store(url)
    assert verify(st) == []
    assert (
        _digests(st) == _digests(Store(tmp_path / "local")) and len(_digests(st)) == 5
    )  # import, ssm, plan, 2 episodes
    for name in local.tables:
        assert st.read_table(name).equals(Store(tmp_path / "local").read_table(name))
    eps, ref = Episodes(url), Episodes(str(tmp_path / "local"))
    assert eps.ids == ref.ids and len(eps) == 2
    a, b = eps.open(eps.ids[0]), ref.open(ref.ids[0])
    assert np.array_equal(a.images_at(17), b.images_at(17)) and np.array_equal(a.actions, b.actions)
    again = build(str(manifest), str(TINY_PIPELINE), url, workers=1)
    assert sum(len(s["built"]) for s in again.record["stages"].values()) == 0  # a no-op rebuild on S3 too


ARRAYS = {"x": (np.arange(10, dtype=np.int32), None)}


def _writer(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True)


def test_a_writer_killed_before_its_marker_leaves_no_object_and_gc_removes_its_copy(s3):
    url, key = f"{s3}/markers", "cd" * 32
    st = Store(url)
    st.write_object("import", "ab" * 32, ARRAYS, {}, {})
    res = _writer(f"""
        import os, numpy as np
        from xspine_data.store import Store
        st = Store({url!r})
        st.fs.pipe_file = lambda *a, **k: os._exit(9)   # die after the data, before the marker
        st.write_object("import", {key!r}, {{"x": (np.arange(10, dtype=np.int32), None)}}, {{"n": 1}}, {{}})
    """)
    assert res.returncode == 9, res.stderr
    assert not st.has("import", key) and [r.key for r in st.iter_objects()] == ["ab" * 32]
    with pytest.raises(StoreError, match="missing or incomplete"):
        st.open_object("import", key)
    left = list(st.iter_temporaries(grace_s=0))
    assert (
        len(left) == 1 and os.path.basename(left[0]).startswith(key + ".") and list(st.iter_temporaries()) == []
    )  # young: kept
    st.write_table("subjects", pa.table({"key": ["ab" * 32]}))
    removed = gc(st, grace_s=0)
    assert removed == {"objects": [], "temporaries": left} and not st.fs.exists(left[0]) and st.has("import", "ab" * 32)
    st.write_object("import", key, ARRAYS, {"n": 1}, {})  # the retry publishes the key afresh
    assert st.verify_object(ObjectRef("import", key)) is None


def test_a_late_duplicate_writer_never_touches_the_published_copy(s3, monkeypatch):
    st = Store(f"{s3}/duplicates")
    key = "ef" * 32
    digest = st.write_object("import", key, ARRAYS, {"n": 1}, {})
    published = st._data_path("import", key)
    real, calls = Store.has, []

    def stale_once(self, stage, k):  # the late writer checked before the first writer's marker landed
        calls.append(k)
        return False if len(calls) == 1 else real(self, stage, k)

    monkeypatch.setattr(Store, "has", stale_once)
    assert st.write_object("import", key, ARRAYS, {"n": 1}, {}) == digest  # it lost the marker race
    monkeypatch.undo()
    assert st._data_path("import", key) == published and st.verify_object(ObjectRef("import", key)) is None
    assert st.read_meta("import", key)["digest"] == digest
    assert list(st.iter_temporaries(grace_s=0)) == []  # the loser removed its own copy


def test_other_processes_writes_are_seen_despite_cached_listings(s3):
    url = f"{s3}/fresh"
    st = Store(url)
    st.write_object("import", "ab" * 32, ARRAYS, {}, {})
    st.write_table("subjects", pa.table({"key": ["ab" * 32]}))
    assert [r.key for r in st.iter_objects()] == ["ab" * 32] and st.table_names() == ["subjects"]  # listings now cached
    res = _writer(f"""
        import numpy as np, pyarrow as pa
        from xspine_data.store import Store
        st = Store({url!r})
        st.write_object("import", {"cd" * 32!r}, {{"x": (np.arange(10, dtype=np.int32), None)}}, {{}}, {{}})
        st.write_table("subjects", pa.table({{"key": ["ab" * 32, "cd" * 32]}}))
        st.write_table("vertebrae", pa.table({{"key": ["cd" * 32]}}))
    """)
    assert res.returncode == 0, res.stderr
    assert st.has("import", "cd" * 32) and [r.key for r in st.iter_objects()] == ["ab" * 32, "cd" * 32]
    assert st.table_names() == ["subjects", "vertebrae"] and st.read_table("subjects").num_rows == 2


def test_the_object_lock_admits_one_build_and_takes_over_a_dead_one(s3):
    st = Store(f"{s3}/locked")
    with st.lock():
        assert json.loads(st.fs.cat_file(st._path("build.lock")))["pid"] == os.getpid()
        with pytest.raises(
            StoreLockedError, match=r"is locked by pid \d+ on .*remove s3://xspine-test/locked/build.lock"
        ):
            with Store(f"{s3}/locked").lock(0.3):
                pass
    assert not st.fs.exists(st._path("build.lock"))  # released
    # a lock left by a killed build on this host (its pid is gone) is taken over
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    st.fs.pipe_file(st._path("build.lock"), json.dumps({**_owner(), "pid": int(dead), "token": "x"}).encode())
    with st.lock(0.0):
        assert json.loads(st.fs.cat_file(st._path("build.lock")))["pid"] == os.getpid()
    # ... but not one from another host, whose pid cannot be checked from here
    st.fs.pipe_file(st._path("build.lock"), json.dumps({**_owner(), "host": "elsewhere", "pid": int(dead)}).encode())
    with pytest.raises(StoreLockedError, match="on elsewhere"):
        with st.lock(0.0):
            pass
    st.fs.rm_file(st._path("build.lock"))


def test_racing_builds_never_hold_the_object_lock_together(s3):
    """Four builds race for a lock a killed build left behind: never two holders at once."""
    import threading

    url = f"{s3}/race"
    st = Store(url)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    ).stdout.strip()
    st.fs.pipe_file(st._path("build.lock"), json.dumps({**_owner(), "pid": int(dead), "token": "x"}).encode())
    holders, most, wins, go = [0], [0], [0], threading.Barrier(4)
    guard = threading.Lock()

    def contend():
        go.wait()
        try:
            with Store(url).lock(5.0):
                with guard:
                    holders[0] += 1
                    most[0] = max(most[0], holders[0])
                    wins[0] += 1
                time.sleep(0.2)
                with guard:
                    holders[0] -= 1
        except StoreLockedError:
            pass

    threads = [threading.Thread(target=contend) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most[0] == 1 and wins[0] == 4  # one at a time, and all got their turn within the wait


def test_a_build_into_s3_killed_mid_episodes_loses_nothing_and_the_rerun_finishes_it(s3, tmp_path):
    import signal

    manifest = write_manifest(
        tmp_path / "m.csv",
        [{"subject": "s3-kill", "ct": "phantom:seed=11,levels=L1-L2,inplane=1.2,slice=2.5", "dataset": "tiny"}],
    )
    url = f"{s3}/killed"
    assert build(str(manifest), str(TINY_PIPELINE), url, workers=1, until="plan").ok
    st = Store(url)
    before = {n: st.read_table(n) for n in st.table_names()}
    cmd = [
        sys.executable,
        "-c",
        "from xspine_data.cli import main; main()",
        "build",
        "-m",
        str(manifest),
        "-p",
        str(TINY_PIPELINE),
        "-s",
        url,
        "-j",
        "1",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    t0 = time.monotonic()
    while not any(r.stage == "episodes" for r in st.iter_objects()):
        assert proc.poll() is None, proc.stderr.read()[-2000:]
        assert time.monotonic() - t0 < 180, "no episode was published"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sum(r.stage == "episodes" for r in st.iter_objects())
    assert 1 <= done < 4
    assert {n: st.read_table(n) for n in st.table_names()}.keys() == before.keys()
    assert all(st.read_table(n).equals(t) for n, t in before.items())  # the last good manifests, untouched
    assert verify(st) == []
    # the killed build's lock object is left behind; this host sees its owner is dead and takes it over
    rerun = build(str(manifest), str(TINY_PIPELINE), url, workers=1)
    assert rerun.ok
    eps = rerun.record["stages"]["episodes"]
    assert len(eps["reused"]) == done and len(eps["built"]) == 4 - done
    assert verify(st) == [] and len(Episodes(url)) == 4
    removed = gc(st, grace_s=0)
    assert removed["objects"] == [] and all(".zarr" in p for p in removed["temporaries"])
    assert list(st.iter_temporaries(grace_s=0)) == [] and verify(st) == []


def test_a_create_whose_retry_is_refused_still_publishes_its_own_copy(s3, monkeypatch):
    """s3fs and botocore retry a PUT whose answer was lost; the retry of our own conditional
    create is refused as "exists". The marker then names our copy: keep it."""
    st = Store(f"{s3}/retried")
    real = type(st.fs).pipe_file

    def lost_answer(self, path, data, mode="overwrite", **kw):
        real(self, path, data, mode=mode, **kw)
        if path.endswith(".complete"):
            raise FileExistsError(path)  # the retry's 412

    monkeypatch.setattr(type(st.fs), "pipe_file", lost_answer)
    digest = st.write_object("import", "ab" * 32, ARRAYS, {}, {})
    monkeypatch.undo()
    assert (
        st.verify_object(ObjectRef("import", "ab" * 32)) is None
        and st.read_meta("import", "ab" * 32)["digest"] == digest
    )


def test_an_unreadable_lock_object_is_waited_on_not_spun_on(s3):
    st = Store(f"{s3}/garbled")
    st.fs.pipe_file(st._path("build.lock"), b"")  # not JSON: an owner we cannot read
    t0 = time.monotonic()
    with pytest.raises(StoreLockedError, match="is locked"):
        with st.lock(0.5):
            pass
    assert 0.4 < time.monotonic() - t0 < 5.0


def test_stores_without_atomic_create_are_refused():
    with pytest.raises(StoreError, match="no atomic exclusive create"):
        Store("http://127.0.0.1:9/store")
