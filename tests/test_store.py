"""Artifact store: atomic publish, immutability, verify, gc, tables, lock."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import zarr

from xspine_data.errors import StoreLockedError
from xspine_data.stages import schemas
from xspine_data.store import Store
from xspine_data.store.tables import SCHEMA_VERSION, to_table

KEY = "ab" + "0" * 62


def _arrays(seed=0):
    rng = np.random.default_rng(seed)
    return {
        "ct": (rng.integers(-1000, 2000, (20, 16, 12)).astype(np.int16), (8, 8, 8)),
        "meshes/L1/faces": (np.arange(30, dtype=np.int32).reshape(10, 3), None),
    }


def test_publish_then_read_back(tmp_path):
    st = Store(tmp_path / "s")
    arrays = _arrays()
    digest = st.write_object("import", KEY, arrays, {"subject": "a"}, {"rows": {}})
    assert st.has("import", KEY)
    g = st.open_object("import", KEY)
    np.testing.assert_array_equal(g["ct"][...], arrays["ct"][0])
    np.testing.assert_array_equal(g["meshes/L1/faces"][...], arrays["meshes/L1/faces"][0])
    assert g.attrs["xspine"]["digest"] == digest and g.attrs["subject"] == "a"
    assert st.verify_object(next(st.iter_objects())) is None


def test_digest_does_not_depend_on_chunking(tmp_path):
    a = _arrays()
    b = {k: (v, None) for k, (v, _) in a.items()}
    d1 = Store(tmp_path / "one").write_object("import", KEY, a, {}, {})
    d2 = Store(tmp_path / "two").write_object("import", KEY, b, {}, {})
    assert d1 == d2


def test_existing_key_is_never_rewritten(tmp_path):
    st = Store(tmp_path / "s")
    d1 = st.write_object("import", KEY, _arrays(0), {}, {})
    path = Path(st.object_path("import", KEY)) / "zarr.json"
    before = path.stat().st_mtime_ns, path.read_bytes()
    d2 = st.write_object("import", KEY, _arrays(1), {}, {})
    assert d1 == d2 and (path.stat().st_mtime_ns, path.read_bytes()) == before


def test_crash_between_write_and_rename_leaves_no_object(tmp_path):
    """A process killed at the rename leaves only a temporary, which gc removes."""
    root = tmp_path / "s"
    code = textwrap.dedent(
        f"""
        import os, numpy as np
        from xspine_data.store import Store
        os.replace = lambda *a, **k: os._exit(9)   # die exactly between write and rename
        Store({str(root)!r}).write_object("import", {KEY!r}, {{"x": (np.ones((4, 4, 4), np.int16), None)}}, {{}}, {{}})
        """
    )
    res = subprocess.run([sys.executable, "-c", code])
    assert res.returncode == 9
    st = Store(root)
    assert not st.has("import", KEY)
    assert list(st.iter_objects()) == []
    assert list(st.iter_temporaries()) == []  # too young: a live writer may own it
    temps = list(st.iter_temporaries(grace_s=0))
    assert len(temps) == 1 and os.path.basename(temps[0]).startswith(".tmp-")
    from xspine_data.pipeline import gc

    assert gc(st)["temporaries"] == []
    removed = gc(st, grace_s=0)
    assert removed["temporaries"] == temps and list(st.iter_temporaries(grace_s=0)) == []


def _chunk_files(obj_dir: Path):
    return sorted(p for p in (obj_dir / "ct").rglob("*") if p.is_file() and p.name != "zarr.json")


def test_verify_catches_one_flipped_byte(tmp_path):
    st = Store(tmp_path / "s")
    st.write_object("import", KEY, _arrays(), {}, {})
    ref = next(st.iter_objects())
    assert st.verify_object(ref) is None
    chunk = _chunk_files(Path(st.object_path("import", KEY)))[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x01
    chunk.write_bytes(bytes(data))
    assert st.verify_object(ref) is not None


def test_verify_catches_edited_attrs(tmp_path):
    st = Store(tmp_path / "s")
    st.write_object("import", KEY, _arrays(), {"subject": "a"}, {})
    meta = Path(st.object_path("import", KEY)) / "zarr.json"
    meta.write_text(meta.read_text().replace('"subject": "a"', '"subject": "b"'))
    assert "differs" in st.verify_object(next(st.iter_objects()))


def test_table_roundtrip_keeps_schema_version_and_categoricals(tmp_path):
    st = Store(tmp_path / "s")
    row = dict(
        subject="a",
        dataset="d",
        level="L1",
        label=31,
        key=KEY,
        centroid_mm=[1.0, 2.0, 3.0],
        bbox_min_mm=[0.0] * 3,
        bbox_max_mm=[1.0] * 3,
        volume_ml=1.0,
        mesh_volume_ml=1.0,
        mesh_area_mm2=2.0,
        n_vertices=3,
        n_faces=4,
        watertight=True,
        truncated=False,
        dropped_fragment_ml=0.0,
        planned_as="L1",
        split="train",
        stale=False,
    )
    st.write_table("vertebrae", to_table(schemas()["vertebrae"], [row]))
    first = Path(st.table_path("vertebrae")).read_bytes()
    st.write_table("vertebrae", to_table(schemas()["vertebrae"], [row]))
    assert Path(st.table_path("vertebrae")).read_bytes() == first  # identical bytes on rewrite
    t = pq.read_table(st.table_path("vertebrae"))
    assert t.schema.metadata[b"xspine.schema_version"].decode() == SCHEMA_VERSION
    df = t.to_pandas()
    assert str(df["level"].dtype) == "category" and df["centroid_mm"][0].tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(ValueError):
        to_table(schemas()["vertebrae"], [{**row, "extra": 1}])


def test_second_lock_holder_is_refused(tmp_path):
    st = Store(tmp_path / "s")
    with st.lock():
        code = f"from xspine_data.store import Store\nwith Store({str(tmp_path / 's')!r}).lock(0.2): pass"
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert res.returncode != 0 and "is locked by pid" in res.stderr
    with st.lock():  # released after the first holder
        pass


def test_lock_in_same_process_times_out(tmp_path):
    a, b = Store(tmp_path / "s"), Store(tmp_path / "s")
    with a.lock():
        with pytest.raises(StoreLockedError):
            with b.lock(0.1):
                pass


def test_fsspec_memory_store_roundtrip():
    """Non-local roots publish by key + completion marker."""
    import fsspec

    st = Store("memory://xspine-test-store")
    arrays = _arrays()
    st.write_object("import", KEY, arrays, {}, {"rows": {}})
    assert st.has("import", KEY)
    marker = st.object_path("import", KEY) + ".complete"
    copy = st._data_path("import", KEY)
    assert fsspec.filesystem("memory").exists(marker) and copy.startswith(
        st.object_path("import", KEY)[: -len(".zarr")] + "."
    )
    np.testing.assert_array_equal(st.open_object("import", KEY)["ct"][...], arrays["ct"][0])
    assert st.verify_object(next(st.iter_objects())) is None
    assert list(st.iter_temporaries(grace_s=0)) == []  # the published copy is no leftover
    # an object without its marker does not exist for readers
    fsspec.filesystem("memory").rm(marker)
    assert not st.has("import", KEY) and list(st.iter_objects()) == []
    assert list(st.iter_temporaries(grace_s=0)) == [copy] and list(st.iter_temporaries()) == []


def test_big_endian_input_stores_and_verifies(tmp_path):
    st = Store(tmp_path / "s")
    big = np.arange(24, dtype=">i2").reshape(2, 3, 4)
    st.write_object("import", KEY, {"ct": (big, None)}, {}, {})
    g = st.open_object("import", KEY)
    np.testing.assert_array_equal(g["ct"][...], big)
    assert st.verify_object(next(st.iter_objects())) is None


def test_store_root_that_is_a_file_is_refused(tmp_path):
    from xspine_data.errors import StoreError

    (tmp_path / "f").write_text("x")
    with pytest.raises(StoreError, match="is a file"):
        Store(tmp_path / "f")
    with pytest.raises(StoreError, match="fsspec URL"):
        Store("nosuchproto://bucket/x")


@pytest.mark.parametrize("where", ["local", "memory"])
def test_both_backends_keep_one_publishing_protocol(tmp_path, where):
    """Two attempts at one key: the first commit publishes, the second loses and leaves nothing behind;
    the capability flags say which mechanism each uses (rename, or an exclusive-create marker)."""
    import uuid

    from xspine_data.store.backends import LocalFS, ObjectFS, open_backend

    root = str(tmp_path / "s") if where == "local" else f"memory://xspine-{uuid.uuid4().hex[:8]}"
    b = open_backend(root)
    assert isinstance(b, LocalFS if where == "local" else ObjectFS)
    assert (b.atomic_rename, b.file_locks) == ((True, True) if where == "local" else (False, False))
    assert b.exclusive_create
    st = Store(root)
    final = st.object_path("import", KEY)
    copies = []
    for value in (1, 2):
        target = b.attempt_path(final, KEY)
        zarr.open_group(b.url(target), mode="w", zarr_format=3).attrs["v"] = value
        copies.append(b.commit(final, target, "digest"))
    assert copies == [True, False] and b.published(final)
    assert zarr.open_group(b.url(b.data_path(final)), mode="r").attrs["v"] == 1  # the first attempt won
    names = b.names(str(Path(final).parent) if where == "local" else final.rsplit("/", 1)[0])
    assert [b.published_key(n, lambda k: final) for n in names if b.published_key(n, lambda k: final)] == [KEY]
    attempts = [n for n in names if b.attempt_of(n)]  # the loser's copy is gone; an object store keeps the winner's
    assert len(attempts) == (0 if where == "local" else 1)
    b.unpublish(final)
    assert not b.published(final)


def test_every_column_is_documented_and_the_docs_hold_them_all():
    from xspine_data.store.tables import columns_markdown
    from xspine_model.dagger import corrections
    from xspine_model.dagger.rounds import ROUNDS_SCHEMA
    from xspine_model.evaluation.evaluate import EVAL_SCHEMA

    every = {**schemas(), **corrections.SCHEMAS, "eval": EVAL_SCHEMA, "dagger_rounds": ROUNDS_SCHEMA}
    for name, schema in every.items():
        for f in schema:
            assert (f.metadata or {}).get(b"doc"), (name, f.name)
    docs = (Path(__file__).resolve().parents[1] / "docs" / "tables.md").read_text()
    assert columns_markdown(every) in docs  # regenerate the Column reference when a schema changes


def test_levels_and_grades_are_categoricals_with_every_value_in_order(tmp_path):
    import pandas as pd

    from xspine_data.anatomy.levels import ALL_LEVELS
    from xspine_model.evaluation.evaluate import EVAL_SCHEMA

    row = {f.name: None for f in schemas()["vertebrae"]}
    row.update(subject="s", dataset="d", level="L1", label=31, key="k", stale=False, split="")
    rows = [row, dict(row, level="T4")]
    pq.write_table(to_table(schemas()["vertebrae"], rows), tmp_path / "v.parquet")
    v = pd.read_parquet(tmp_path / "v.parquet")
    assert list(v.level.cat.categories) == list(ALL_LEVELS) and v.level.cat.ordered
    assert list(v.sort_values("level").level) == ["T4", "L1"]  # anatomical, not alphabetical
    e = {f.name: None for f in EVAL_SCHEMA}
    pq.write_table(to_table(EVAL_SCHEMA, [dict(e, grade="B", level="L2")]), tmp_path / "e.parquet")
    g = pd.read_parquet(tmp_path / "e.parquet").grade
    assert list(g.cat.categories) == ["A", "B", "C", "D", "E"]
    assert g.value_counts().to_dict() == {"A": 0, "B": 1, "C": 0, "D": 0, "E": 0}
    with pytest.raises(ValueError, match="Expected grade in"):
        to_table(EVAL_SCHEMA, [dict(e, grade="F")])


def test_reading_a_table_lets_the_interpreter_exit_cleanly(tmp_path):
    """pyarrow reading a Python file object on its thread pool aborted the interpreter at exit
    (status 134, "terminate called without an active exception"), so every CLI command that read
    a table failed after its work. Three fresh interpreters (the abort came 3 times in 4)."""
    import subprocess
    import sys

    st = Store(tmp_path / "s")
    st.write_table("splits", to_table(schemas()["splits"], []))
    code = f"from xspine_data.store import Store; Store({str(tmp_path / 's')!r}).read_table('splits')"
    for _ in range(3):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
