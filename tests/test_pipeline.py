"""Builds: caching, selective rebuilds, failure isolation, dry runs, locking."""

import shutil
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from helpers import REPO, TINY_MANIFEST, TINY_PIPELINE, write_manifest

from xspine_data.anatomy import totalseg
from xspine_data.config import SsmParams, load_pipeline
from xspine_data.errors import ConfigError, ManifestError, StoreError, StoreLockedError
from xspine_data.pipeline import build, gc, store_status, verify
from xspine_data.store import Store


@pytest.fixture(scope="module")
def files(tmp_path_factory, small_phantom):
    """Good subjects A, B and one broken subject per kind of bad input."""
    ph = small_phantom
    root = tmp_path_factory.mktemp("subjects")

    def put(name, ct=ph.ct, labels=ph.labels, affine=ph.affine, seg_affine=None):
        d = root / name
        d.mkdir()
        if ct is not None:
            nib.save(nib.Nifti1Image(ct, affine), str(d / "ct.nii.gz"))
        totalseg.write_multilabel(d / "seg.nii.gz", labels, affine if seg_affine is None else seg_affine)
        return {"subject": name, "ct": f"{name}/ct.nii.gz", "seg": f"{name}/seg.nii.gz"}

    good = [put("good-a"), put("good-b", ct=(ph.ct + 1).astype(np.int16))]
    shifted = ph.affine.copy()
    shifted[1, 3] += 2.0
    nan_ct = ph.ct.astype(np.float32)
    nan_ct[3, 3, 3] = np.nan
    no_spine = np.where(ph.labels > 0, 44, 0).astype(np.uint8)  # everything labelled C7
    bad = {
        "missing": {"subject": "missing", "ct": "missing/ct.nii.gz", "seg": "missing/seg.nii.gz"},
        "truncated": put("truncated"),
        "four-d": put("four-d", ct=np.repeat(ph.ct[..., None], 2, axis=3)),
        "affine": put("affine", seg_affine=shifted),
        "grid": put("grid", labels=ph.labels[:, :-1]),
        "no-levels": put("no-levels", labels=no_spine),
        "nan": put("nan", ct=nan_ct),
    }
    p = root / "truncated" / "ct.nii.gz"
    p.write_bytes(p.read_bytes()[:2000])
    return root, good, bad


def _manifest(root, rows, name="m.csv"):
    return str(write_manifest(root / name, rows))


def _snapshot(store_root):
    """Bytes of every object file and manifest (what 'nothing changes' means)."""
    out = {}
    for p in sorted(Path(store_root).rglob("*")):
        if p.is_file() and ("objects" in p.parts or "manifests" in p.parts):
            out[str(p.relative_to(store_root))] = p.read_bytes()
    return out


def _build(root, rows, store, **kw):
    """The runner's mechanics on the import stage (the later stages are tested in test_plan)."""
    kw.setdefault("until", "import")
    return build(_manifest(root, rows), str(TINY_PIPELINE), str(store), workers=1, **kw)


def test_rebuild_builds_nothing_and_one_changed_file_rebuilds_one(files, tmp_path):
    root, good, _ = files
    work = tmp_path / "in"
    shutil.copytree(root / "good-a", work / "good-a")
    shutil.copytree(root / "good-b", work / "good-b")
    store = tmp_path / "store"
    r1 = _build(work, good, store)
    assert r1.ok and len(r1.record["stages"]["import"]["built"]) == 2
    r2 = _build(work, good, store)
    assert r2.record["stages"]["import"]["built"] == [] and len(r2.record["stages"]["import"]["reused"]) == 2
    # change one subject's CT: only that subject is rebuilt
    img = nib.load(str(work / "good-b" / "ct.nii.gz"))
    data = np.asanyarray(img.dataobj).copy()
    data[0, 0, 0] += 5
    nib.save(nib.Nifti1Image(data, img.affine), str(work / "good-b" / "ct.nii.gz"))
    r3 = _build(work, good, store)
    assert [b["subject"] for b in r3.record["stages"]["import"]["built"]] == ["good-b"]
    assert [b["subject"] for b in r3.record["stages"]["import"]["reused"]] == ["good-a"]
    # the old good-b object is now unreferenced: gc removes exactly it
    removed = gc(Store(store))
    assert len(removed["objects"]) == 1 and verify(Store(store)) == []


def test_changing_an_import_param_rebuilds_all(files, tmp_path):
    root, good, _ = files
    store = tmp_path / "store"
    _build(root, good, store)
    pipe = tmp_path / "p.toml"
    pipe.write_text(TINY_PIPELINE.read_text().replace("margin_mm = 8.0", "margin_mm = 9.0"))
    r = build(_manifest(root, good), str(pipe), str(store), workers=1)
    assert len(r.record["stages"]["import"]["built"]) == 2 and r.record["stages"]["import"]["reused"] == []


def test_manifest_level_columns_do_not_rebuild(files, tmp_path):
    root, good, _ = files
    store = tmp_path / "store"
    _build(root, good, store)
    r = _build(root, [{**g, "dataset": "renamed", "tags": "x"} for g in good], store)
    assert r.record["stages"]["import"]["built"] == []
    df = Store(store).read_table("subjects").to_pandas()
    assert set(df["dataset"]) == {"renamed"} and set(df["tags"]) == {"x"}


def test_bad_inputs_fail_alone_with_one_line_errors(files, tmp_path):
    root, good, bad = files
    store = tmp_path / "store"
    assert _build(root, good, store).ok
    before = _snapshot(store)
    rows = (
        good
        + list(bad.values())
        + [
            {"subject": "dup", "ct": "phantom:seed=1,levels=L1"},
            {"subject": "dup", "ct": "phantom:seed=2,levels=L1"},
            {"subject": "../x", "ct": "phantom:seed=3,levels=L1"},
        ]
    )
    res = _build(root, rows, store)
    assert not res.ok
    failed = {f["subject"]: f for f in res.record["stages"]["import"]["failed"]}
    assert set(failed) == set(bad) | {"dup", "../x"}
    causes = {
        "missing": "does not exist",
        "truncated": "truncated or corrupt",
        "four-d": "3-D",
        "affine": "affine",
        "grid": "grid",
        "no-levels": "no vertebra of levels",
        "nan": "NaN",
        "dup": "duplicate",
        "../x": "unsafe",
    }
    files_named = {  # which input each error must blame
        "missing": "missing/ct.nii.gz",
        "truncated": "truncated/ct.nii.gz",
        "four-d": "four-d/ct.nii.gz",
        "affine": "affine/seg.nii.gz",
        "grid": "grid/seg.nii.gz",
        "no-levels": "no-levels/seg.nii.gz",
        "nan": "nan/ct.nii.gz",
        "dup": "m.csv line",
        "../x": "m.csv line",
    }
    for sid, needle in causes.items():
        f = failed[sid]
        assert needle in f["cause"], (sid, f)
        assert "\n" not in f["cause"] and files_named[sid] in f["file"], (sid, f)
        assert "traceback" not in f, (sid, f)  # expected failures are not crashes
    assert sorted(res.record["stages"]["import"]["reused"], key=lambda r: r["subject"])[0]["subject"] == "good-a"
    # nothing already built changed
    assert _snapshot(store) == before
    st = store_status(Store(store))
    assert (
        st["stages"]["import"]["failed"] == len(res.record["stages"]["import"]["failed"]) == 10
        and st["stages"]["import"]["built"] == 2
    )


def test_failed_subject_keeps_its_last_good_rows(files, tmp_path):
    root, good, _ = files
    work = tmp_path / "in"
    shutil.copytree(root / "good-a", work / "good-a")
    store = tmp_path / "store"
    _build(work, good[:1], store)
    before = Store(store).read_table("subjects").to_pylist()
    p = work / "good-a" / "ct.nii.gz"
    p.write_bytes(p.read_bytes()[:1000])
    res = _build(work, good[:1], store)
    assert not res.ok
    assert before[0]["stale"] is False
    assert Store(store).read_table("subjects").to_pylist() == [dict(r, stale=True) for r in before]
    assert gc(Store(store))["objects"] == []  # its object is still referenced


@pytest.mark.parametrize("column", ["colour", "Subject"])
def test_unknown_manifest_column_stops_before_work(files, tmp_path, column):
    root, good, _ = files
    m = tmp_path / "m.csv"
    m.write_text(f"subject,ct,seg,{column}\na,phantom:seed=1,,x\n")
    with pytest.raises(ManifestError, match="unknown column"):
        build(str(m), str(TINY_PIPELINE), str(tmp_path / "store"))
    assert not (tmp_path / "store" / "manifests").exists()


def test_unknown_pipeline_key_stops_before_work(files, tmp_path):
    root, good, _ = files
    pipe = tmp_path / "p.toml"
    pipe.write_text("[import]\nspacing = 0.5\n")
    with pytest.raises(ConfigError, match="unknown key 'spacing'") as e:
        build(_manifest(root, good), str(pipe), str(tmp_path / "store"))
    assert str(pipe) in str(e.value)
    pipe.write_text("[imports]\nspacing_mm = 0.5\n")
    with pytest.raises(ConfigError, match="unknown pipeline key 'imports'"):
        build(_manifest(root, good), str(pipe), str(tmp_path / "store"))
    pipe.write_text("[import]\nspacing_mm = -1.0\n")
    with pytest.raises(ConfigError, match="spacing_mm"):
        build(_manifest(root, good), str(pipe), str(tmp_path / "store"))


def test_dry_run_writes_nothing(files, tmp_path):
    root, good, _ = files
    res = _build(root, good, tmp_path / "store", dry_run=True)
    assert [u.status for u in res.plan.units] == ["build", "build"]
    assert not (tmp_path / "store" / "objects").exists() and not (tmp_path / "store" / "manifests").exists()


def test_until_must_name_a_stage(files, tmp_path):
    root, good, _ = files
    with pytest.raises(ConfigError, match="to build until"):
        _build(root, good, tmp_path / "store", until="episodes-typo")
    assert _build(root, good, tmp_path / "store", until="import").ok


def test_locked_store_refuses_a_second_build(files, tmp_path):
    root, good, _ = files
    store = tmp_path / "store"
    with Store(store).lock():
        with pytest.raises(StoreLockedError, match="locked"):
            _build(root, good, store, wait_s=0.1)


@pytest.mark.parametrize("where", [{"workers": 2}, {"scheduler": "local:2"}], ids=["pool", "dask"])
def test_parallel_builds_equal_the_serial_build(tiny_store, tmp_path, where):
    """Two workers on the local pool, or a 2-worker Dask LocalCluster, write the
    same object and manifest bytes (so the same digests) as one process did."""
    if "scheduler" in where:
        pytest.importorskip("distributed")
    b = build(str(TINY_MANIFEST), str(TINY_PIPELINE), str(tmp_path / "b"), **where)
    assert b.ok, b.record
    assert _snapshot(tmp_path / "b") == _snapshot(tiny_store)


@pytest.mark.parametrize(
    "where, match",
    [
        ({"scheduler": "local:0"}, "local:N with N >= 1"),
        ({"scheduler": "mpi://x"}, "tcp://HOST:PORT or local:N"),
        ({"scheduler": "tcp://localhost:abc"}, "tcp://HOST:PORT or local:N"),
        ({"scheduler": "local:2", "workers": 2}, "not both"),
    ],
)
def test_bad_schedulers_stop_before_work(files, tmp_path, where, match):
    root, good, _ = files
    with pytest.raises(ConfigError, match=match):
        build(_manifest(root, good), str(TINY_PIPELINE), str(tmp_path / "s"), until="import", **where)
    assert not (tmp_path / "s" / "objects").exists()


def test_parquet_manifest_and_embedded_demo_plan(tmp_path):
    import pandas as pd

    m = tmp_path / "m.parquet"
    pd.DataFrame([{"subject": "p1", "ct": "phantom:seed=1,levels=L1,inplane=1.5", "seg": ""}]).to_parquet(m)
    assert build(str(m), str(TINY_PIPELINE), str(tmp_path / "s"), workers=1, until="import").ok
    # no arguments: the embedded demo manifest with the packaged demo pipeline (a small, coarse atlas)
    plan = build(None, None, str(tmp_path / "demo"), dry_run=True).plan
    assert [u.subject for u in plan.units] == ["demo-01", "demo-02", "demo-03"]
    assert plan.pipeline.import_.spacing_mm == 0.5 and all(u.status == "build" for u in plan.units)
    assert plan.pipeline.name == "demo" and plan.pipeline.ssm.atlas_subjects == 4
    # a manifest without --pipeline: the study-quality default (8 members, 1.5 mm), the same as the demo elsewhere
    plan = build(str(m), None, str(tmp_path / "mine"), dry_run=True).plan
    assert plan.pipeline.name == "default" and plan.pipeline.ssm == SsmParams()  # the study's atlas
    assert (plan.pipeline.ssm.atlas_subjects, plan.pipeline.ssm.template_spacing_mm) == (8, 1.5)
    demo = load_pipeline("demo")
    assert (plan.pipeline.import_, plan.pipeline.sim, plan.pipeline.episodes) == (demo.import_, demo.sim, demo.episodes)


def test_tables_of_one_build_share_a_generation(tmp_path):
    manifest = REPO / "manifests" / "tiny.csv"
    build(str(manifest), str(TINY_PIPELINE), str(tmp_path / "s"), workers=1, until="import")
    st = Store(tmp_path / "s")
    gens = {st.read_table(n).schema.metadata[b"xspine.generation"] for n in ("subjects", "vertebrae")}
    assert len(gens) == 1


def test_gc_refuses_a_store_without_manifests(tmp_path):
    manifest = REPO / "manifests" / "tiny.csv"
    build(str(manifest), str(TINY_PIPELINE), str(tmp_path / "s"), workers=1, until="import")
    shutil.rmtree(tmp_path / "s" / "manifests")
    with pytest.raises(StoreError, match="no manifests"):
        gc(Store(tmp_path / "s"))
    # the last build record still protects its objects, even with --force
    assert gc(Store(tmp_path / "s"), force=True)["objects"] == []


def test_damaged_cached_object_fails_its_unit_only(tmp_path):
    manifest = REPO / "manifests" / "tiny.csv"
    build(str(manifest), str(TINY_PIPELINE), str(tmp_path / "s"), workers=1, until="import")
    st = Store(tmp_path / "s")
    ref = next(st.iter_objects())
    (Path(st.object_path(ref.stage, ref.key)) / "zarr.json").write_text("{not json")
    res = build(str(manifest), str(TINY_PIPELINE), str(tmp_path / "s"), workers=1, until="import")
    (failed,) = res.record["stages"]["import"]["failed"]
    assert "damaged" in failed["cause"] and ref.key in failed["file"]
    assert len(res.record["stages"]["import"]["reused"]) == 1


def test_unreadable_input_path_is_a_unit_error(files, tmp_path):
    root, good, _ = files
    seg_dir = tmp_path / "odd" / "segmentations"
    (seg_dir / "vertebrae_L1.nii.gz").mkdir(parents=True)  # a folder where a file should be
    shutil.copy(root / "good-a" / "ct.nii.gz", tmp_path / "odd" / "ct.nii.gz")
    rows = [{"subject": "odd", "ct": str(tmp_path / "odd" / "ct.nii.gz"), "seg": str(seg_dir)}]
    res = _build(tmp_path, rows, tmp_path / "store")
    (failed,) = res.record["stages"]["import"]["failed"]
    assert failed["subject"] == "odd" and "vertebrae_L1.nii.gz" in (failed["file"] or "") + failed["cause"]


def test_a_worker_running_other_code_refuses_the_unit(tmp_path):
    """A cluster worker whose xspine or stage version differs from the driver's must not
    publish under the driver's key."""
    from xspine_data.pipeline import _code, _run_unit

    out = _run_unit("import", None, None, {}, "ab" * 32, str(tmp_path / "s"), ("0.0.0", _code("import")[1]))
    assert "install the same code on both" in out["error"] and not (tmp_path / "s").exists()


@pytest.mark.parametrize("where", [0.25, 0.5, 0.9, -4096])
def test_a_corrupted_gzip_input_fails_its_subject(files, tmp_path, where):
    """4 KB of random bytes inside a .nii.gz: nibabel may read wrong voxels without error
    (it stops before the CRC), so every .gz input is checked whole before it is keyed."""
    root, good, _ = files
    work = tmp_path / "in"
    shutil.copytree(root / "good-a", work / "bad")
    p = work / "bad" / "ct.nii.gz"
    raw = bytearray(p.read_bytes())
    at = int(len(raw) * where) if where > 0 else len(raw) + where
    raw[at : at + 4096] = np.random.default_rng(at).bytes(len(raw[at : at + 4096]))
    p.write_bytes(bytes(raw))
    res = _build(work, [{"subject": "bad", "ct": "bad/ct.nii.gz", "seg": "bad/seg.nii.gz"}], tmp_path / "s")
    assert not res.ok
    (f,) = res.record["stages"]["import"]["failed"]
    assert "corrupt" in f["cause"] and "ct column" in f["cause"] and f["file"].endswith("bad/ct.nii.gz"), f
    assert "\n" not in f["cause"]


def test_a_missing_input_names_its_manifest_column(files, tmp_path):
    root, good, _ = files
    rows = [{"subject": "s", "ct": good[0]["ct"], "seg": "nowhere/seg.nii.gz"}]
    (f,) = _build(root, rows, tmp_path / "s").record["stages"]["import"]["failed"]
    assert "does not exist (seg column)" in f["cause"] and f["file"].endswith("nowhere/seg.nii.gz"), f
