"""Stages ssm + plan on phantoms: accuracy against ground truth, the independent
voxel check, caching, user atlases from Slicer markups, and bad input."""

import shutil

import numpy as np
import pytest
import trimesh
from helpers import TINY_MANIFEST, TINY_PIPELINE, write_manifest

from xspine_data.anatomy.markups import write_trajectories
from xspine_data.anatomy.phantom import PhantomSpec, make_phantom
from xspine_data.atlas import phantom_member
from xspine_data.config import load_pipeline
from xspine_data.errors import ConfigError
from xspine_data.geometry.voxels import cylinder_outside_mask
from xspine_data.pipeline import build, verify
from xspine_data.stages.plan import mesh_problem
from xspine_data.store import Store


def _truth(store, subject):
    src = next(r["source"] for r in store.read_table("subjects").to_pylist() if r["subject"] == subject)
    return make_phantom(PhantomSpec.from_uri(src)).truth


def test_phantom_pedicles_are_planned_close_to_the_truth(tiny_store):
    """tiny-01 (L1, L2, no fracture) at the CI resolution (1.5 mm, 4 atlas members):
    every pedicle accepted, entry <= 1.5 mm and direction <= 3 deg from the
    phantom's construction axis, isthmus width within one import voxel (1.5 mm: the
    mesh is extracted at that spacing; the v3 phantom of this seed measures 1.4 mm
    narrow at one pedicle)."""
    st = Store(tiny_store)
    truth = _truth(st, "tiny-01")
    rows = [r for r in st.read_table("trajectories").to_pylist() if r["subject"] == "tiny-01"]
    assert len(rows) == 4
    for r in rows:
        tr = truth["levels"][r["level"]]["pedicles"][r["side"]]
        assert r["accepted"], r["reason"]
        assert np.linalg.norm(np.array(r["entry_mm"]) - tr["entry"]) <= 1.5
        assert np.degrees(np.arccos(np.clip(np.dot(r["direction"], tr["direction"]), -1, 1))) <= 3.0
        assert abs(r["isthmus_width_mm"] - tr["isthmus_width_mm"]) <= 1.5
        assert (
            abs(r["transverse_deg"] - tr["transverse_deg"]) <= 3.0
            and abs(r["sagittal_deg"] - tr["sagittal_deg"]) <= 3.0
        )
        assert r["mean_wall_mm"] >= 1.0 and not r["breach"] and r["min_wall_mm"] >= 1.0 - 1e-6


def test_accepted_trajectories_stay_inside_the_voxel_mask(tiny_store):
    """Independent of the mesh and of fcl: the 2 mm cylinder from full docking
    to the target, sampled densely, lies inside the vertebra's voxel mask."""
    st = Store(tiny_store)
    vert = {(r["subject"], r["level"]): r["label"] for r in st.read_table("vertebrae").to_pylist()}
    n = 0
    for r in st.read_table("trajectories").to_pylist():
        if not r["accepted"]:
            continue
        g = st.open_object("import", r["import_key"])
        mask = np.asarray(g["labels"][...]) == vert[(r["subject"], r["level"])]
        d = np.array(r["direction"])
        start = np.array(r["entry_mm"]) + r["dock_depth_mm"] * d
        assert (
            cylinder_outside_mask(mask, np.asarray(g.attrs["affine"]), start, np.array(r["target_mm"]), 1.0) == 0.0
        ), r["trajectory"]
        n += 1
    assert n >= 6


def test_plan_table_and_objects(tiny_store):
    st = Store(tiny_store)
    t = st.read_table("trajectories").to_pandas()
    assert len(t) == 8 and set(t.side.astype(str)) == {"left", "right"}
    assert (t.trajectory == t.subject.astype(str) + "/" + t.level.astype(str) + "/" + t.side.astype(str)).all()
    d = np.stack(t.direction.to_numpy())
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    length = np.linalg.norm(np.stack(t.target_mm.to_numpy()) - np.stack(t.entry_mm.to_numpy()), axis=1)
    assert np.allclose(length, t.length_mm)
    ssm = st.read_table("ssm").to_pandas()
    assert list(ssm.level.astype(str)) == ["T12", "L1", "L2"] and (ssm.n_members == 4).all()
    g = st.open_object("plan", t.key.iloc[0])
    assert g["trajectories"].shape == (2, 2, 3) and g["pose"].shape == (4, 4)
    assert np.allclose(np.asarray(g["trajectories"][...])[0, 0], t.entry_mm.iloc[0])
    assert verify(st) == []


def test_adding_a_subject_replans_no_one(tiny_store, tmp_path):
    store = tmp_path / "s"
    shutil.copytree(tiny_store, store)
    rows = [
        {"subject": "tiny-01", "ct": "phantom:seed=11,levels=L1-L2,inplane=1.2,slice=2.5", "dataset": "tiny"},
        {
            "subject": "tiny-02",
            "ct": "phantom:seed=12,levels=T12-L1,fracture=L1:biconcave:2,inplane=1.2,slice=2.5",
            "dataset": "tiny",
            "tags": "fracture",
        },
        {"subject": "tiny-03", "ct": "phantom:seed=13,levels=L2,inplane=1.2,slice=2.5", "dataset": "tiny"},
    ]
    res = build(str(write_manifest(tmp_path / "m.csv", rows)), str(TINY_PIPELINE), str(store), workers=1)
    assert res.ok, res.record
    s = res.record["stages"]
    assert len(s["ssm"]["built"]) == 0 and len(s["ssm"]["reused"]) == 3
    assert [e["unit"] for e in s["plan"]["built"]] == ["tiny-03/L2"] and len(s["plan"]["reused"]) == 4


def test_plans_are_deterministic(tiny_store, tmp_path):
    """A fresh build of one subject gives the same plan object (digest) and rows."""
    m = write_manifest(
        tmp_path / "m.csv",
        [{"subject": "tiny-01", "ct": "phantom:seed=11,levels=L1-L2,inplane=1.2,slice=2.5", "dataset": "tiny"}],
    )
    res = build(str(m), str(TINY_PIPELINE), str(tmp_path / "s"), workers=1)
    assert res.ok
    a, b = Store(tiny_store), Store(tmp_path / "s")
    for e in res.record["stages"]["plan"]["built"]:
        assert a.read_meta("plan", e["key"])["digest"] == b.read_meta("plan", e["key"])["digest"]
    ta = [r for r in a.read_table("trajectories").to_pylist() if r["subject"] == "tiny-01"]
    assert ta == b.read_table("trajectories").to_pylist()


def test_shape_models_from_the_machine_cache_equal_those_built_from_scratch(tiny_store, tmp_path, monkeypatch):
    """``XSPINE_ATLAS_CACHE``: a level built from scratch writes its model there, the same model a
    store built without the cache holds; a second store takes it from there without generating
    the atlas; a damaged entry is built again."""
    from xspine_data import atlas
    from xspine_data.stages import ssm

    m = write_manifest(
        tmp_path / "m.csv",
        [{"subject": "one", "ct": "phantom:seed=11,levels=L1,inplane=1.2,slice=2.5", "dataset": "tiny"}],
    )
    cache = tmp_path / "cache"
    monkeypatch.setenv(ssm.CACHE_ENV, str(cache))

    def models(root):
        store = Store(root)
        return {r["level"]: (r["key"], ssm.load(store, r["key"])) for r in store.read_table("ssm").to_pylist()}

    assert build(str(m), str(TINY_PIPELINE), str(tmp_path / "a"), workers=1, until="ssm").ok
    key, built = models(tmp_path / "a")["L1"]
    assert (cache / f"ssm-{key}.npz").exists()
    monkeypatch.delenv(ssm.CACHE_ENV)
    ref_key, ref = models(tiny_store)["L1"]  # the session's store (its own build or the cache)
    assert ref_key == key and all(
        np.array_equal(a, b) for a, b in zip(built.to_arrays().values(), ref.to_arrays().values())
    )
    monkeypatch.setenv(ssm.CACHE_ENV, str(cache))

    def no_atlas(*a, **k):
        raise AssertionError("the atlas was generated again")

    with monkeypatch.context() as mp:
        mp.setattr(atlas, "members_for", no_atlas)
        assert build(str(m), str(TINY_PIPELINE), str(tmp_path / "b"), workers=1, until="ssm").ok
    again = models(tmp_path / "b")["L1"][1]
    assert all(np.array_equal(a, b) for a, b in zip(built.to_arrays().values(), again.to_arrays().values()))
    (cache / f"ssm-{key}.npz").write_bytes(b"PK\x03\x04 truncated")
    assert build(str(m), str(TINY_PIPELINE), str(tmp_path / "c"), workers=1, until="ssm").ok
    assert np.array_equal(models(tmp_path / "c")["L1"][1].mean, built.mean)
    assert ssm._from_cache("L1", key) is not None  # written over with a whole file


@pytest.fixture(scope="module")
def user_atlas(tmp_path_factory):
    """An L1 atlas of three phantom vertebrae exported as a user would: STL
    meshes in LPS (Slicer's model export) and Slicer line markups."""
    root = tmp_path_factory.mktemp("atlas")
    imp = load_pipeline(TINY_PIPELINE).import_
    rows = ["subject,level,mesh,annotations,frame"]
    for seed in (9001, 9002, 9003):
        m = phantom_member(PhantomSpec(seed=seed, levels=("L1",)), "L1", imp)
        lps = m.vertices * [-1.0, -1.0, 1.0]
        trimesh.Trimesh(lps, m.faces).export(root / f"case{seed}.stl")
        write_trajectories(
            root / f"case{seed}.mrk.json",
            {"left": (m.landmarks[0], m.landmarks[1]), "right": (m.landmarks[2], m.landmarks[3])},
        )
        rows.append(f"case{seed},L1,case{seed}.stl,case{seed}.mrk.json,LPS")
    (root / "atlas.csv").write_text("\n".join(rows) + "\n")
    return root


def _pipeline_with_atlas(tmp_path, atlas_csv, min_members=3):
    text = TINY_PIPELINE.read_text().replace("[ssm]\n", f'[ssm]\natlas = "{atlas_csv}"\nmin_members = {min_members}\n')
    p = tmp_path / "p.toml"
    p.write_text(text)
    return p


def test_user_atlas_plans_its_levels_and_rejects_the_others(user_atlas, tmp_path):
    m = write_manifest(
        tmp_path / "m.csv", [{"subject": "a", "ct": "phantom:seed=11,levels=L1-L2,inplane=1.2,slice=2.5"}]
    )
    res = build(str(m), str(_pipeline_with_atlas(tmp_path, user_atlas / "atlas.csv")), str(tmp_path / "s"), workers=1)
    assert res.ok, res.record
    t = Store(tmp_path / "s").read_table("trajectories").to_pandas()
    l1, l2 = t[t.level == "L1"], t[t.level == "L2"]
    assert l1.accepted.all() and (l1.ssm_rmse_mm < 2.0).all()  # 3 members at 1.5 mm: about a voxel (gate 3 mm)
    truth = make_phantom(PhantomSpec.from_uri("phantom:seed=11,levels=L1-L2,inplane=1.2,slice=2.5")).truth
    for r in l1.itertuples():
        # the atlas frame is member 1's world frame, not the vertebra's: accuracy, not angles, is what carries over
        assert np.linalg.norm(np.array(r.entry_mm) - truth["levels"]["L1"]["pedicles"][r.side]["entry"]) <= 2.0
    assert (~l2.accepted).all() and (l2.reason == "no atlas members for level L2").all() and (l2.key == "").all()
    assert res.record["stages"]["plan"]["skipped"][0]["unit"] == "a/L2"
    assert verify(Store(tmp_path / "s")) == []


def test_atlas_with_missing_annotations_fails_that_level_clearly(user_atlas, tmp_path):
    atlas = tmp_path / "atlas"
    shutil.copytree(user_atlas, atlas)
    (atlas / "case9002.mrk.json").unlink()
    m = write_manifest(
        tmp_path / "m.csv", [{"subject": "a", "ct": "phantom:seed=11,levels=L1-L2,inplane=1.2,slice=2.5"}]
    )
    res = build(str(m), str(_pipeline_with_atlas(tmp_path, atlas / "atlas.csv")), str(tmp_path / "s"), workers=1)
    assert not res.ok
    (f,) = res.record["stages"]["ssm"]["failed"]
    assert (
        "2 usable atlas member(s) for L1, need 3" in f["cause"]
        and "case9002.mrk.json" in f["cause"]
        and "does not exist" in f["cause"]
    )
    (p,) = res.record["stages"]["plan"]["failed"]
    assert p["unit"] == "a/L1" and "shape model of L1 failed" in p["cause"]
    # with two members allowed, the level builds and notes the one left out
    res = build(
        str(m), str(_pipeline_with_atlas(tmp_path, atlas / "atlas.csv", min_members=2)), str(tmp_path / "s"), workers=1
    )
    assert res.ok
    (row,) = Store(tmp_path / "s").read_table("ssm").to_pylist()
    assert row["n_members"] == 2 and "case9002" in row["notes"]


def test_a_broken_atlas_csv_stops_the_build_before_any_work(tmp_path):
    bad = tmp_path / "atlas.csv"
    bad.write_text("subject,level,mesh\nx,L1,x.stl\n")
    with pytest.raises(ConfigError, match="annotations"):
        build(str(TINY_MANIFEST), str(_pipeline_with_atlas(tmp_path, bad)), str(tmp_path / "s"))
    assert not (tmp_path / "s" / "objects").exists()


def test_broken_or_tiny_meshes_are_named():
    box = trimesh.creation.box((30, 30, 30))
    v, f = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=3.0)
    assert mesh_problem(v, f) == ""
    assert "fragment" in mesh_problem(box.vertices, box.faces)
    assert "not closed" in mesh_problem(v, f[:-5])
    small = trimesh.creation.icosphere(subdivisions=4, radius=3.0)
    assert "under 1 ml" in mesh_problem(small.vertices, small.faces)


def test_a_broken_vertebra_mesh_gives_rejected_rows_with_the_reason(tmp_path):
    from xspine_data.config import PlanParams
    from xspine_data.manifest import SubjectInput
    from xspine_data.stages import plan as plan_stage

    st = Store(tmp_path / "s")
    box = trimesh.creation.box((30, 30, 30))
    st.write_object(
        "import",
        "k" * 64,
        {"meshes/L1/vertices": (box.vertices, None), "meshes/L1/faces": (box.faces.astype(np.int32), None)},
        {},
        {},
    )
    subject = SubjectInput("x", "phantom:seed=1", None, "d", "auto", "", 2)
    inputs = {"subject": "x", "level": "L1", "import": "k" * 64, "ssm": "no-model-needed"}
    rows = plan_stage.run(subject, PlanParams(), inputs, "p" * 64, st)["trajectories"]
    assert [r["side"] for r in rows] == ["left", "right"]
    assert all(not r["accepted"] and r["reason"] == "mesh unusable: 12 triangles (under 500: a fragment)" for r in rows)
    assert st.has("plan", "p" * 64)  # cached: the same broken mesh is not re-planned


def test_a_failed_level_keeps_its_last_good_rows_only_for_current_subjects(user_atlas, tmp_path):
    """Stale rows come back for the subjects still in the manifest, never for one removed."""
    atlas = tmp_path / "atlas"
    shutil.copytree(user_atlas, atlas)
    pipe = _pipeline_with_atlas(tmp_path, atlas / "atlas.csv")
    two = [
        {"subject": "a", "ct": "phantom:seed=11,levels=L1,inplane=1.2,slice=2.5"},
        {"subject": "b", "ct": "phantom:seed=12,levels=L1,inplane=1.2,slice=2.5"},
    ]
    assert build(str(write_manifest(tmp_path / "m2.csv", two)), str(pipe), str(tmp_path / "s"), workers=1).ok
    (atlas / "case9002.mrk.json").unlink()  # the L1 model can no longer be built
    res = build(str(write_manifest(tmp_path / "m1.csv", two[:1])), str(pipe), str(tmp_path / "s"), workers=1)
    assert not res.ok
    t = Store(tmp_path / "s").read_table("trajectories").to_pandas()
    assert set(t.subject.astype(str)) == {"a"} and t.stale.all() and len(t) == 2


def test_a_plan_that_crashes_fails_alone_and_leaves_stand_in_rows(tmp_path, monkeypatch):
    from xspine_data.stages import plan as plan_stage

    def boom(*a, **k):
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(plan_stage, "plan_vertebra", boom)
    m = write_manifest(tmp_path / "m.csv", [{"subject": "a", "ct": "phantom:seed=11,levels=L1,inplane=1.2,slice=2.5"}])
    res = build(str(m), str(TINY_PIPELINE), str(tmp_path / "s"), workers=1)
    assert not res.ok
    (f,) = res.record["stages"]["plan"]["failed"]
    assert (
        f["unit"] == "a/L1" and "unexpected RuntimeError: simulated bug" in f["cause"] and "Traceback" in f["traceback"]
    )
    t = Store(tmp_path / "s").read_table("trajectories").to_pandas()
    assert (
        len(t) == 2
        and (~t.accepted).all()
        and t.reason.str.startswith("planning failed: unexpected RuntimeError").all()
    )
