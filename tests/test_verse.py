"""VerSe import: label map, centroid files, transitional vertebrae, the phantom writer."""

import json

import nibabel as nib
import nibabel.orientations as nio
import numpy as np
import pandas as pd
import pytest
from helpers import REPO, TINY_PIPELINE, flip_to_ras, write_manifest

from xspine_data.anatomy import totalseg, verse
from xspine_data.anatomy.levels import STORE_IDS, VERSE_IDS, planned_as, with_transitional
from xspine_data.anatomy.phantom import PhantomSpec, make_phantom
from xspine_data.anatomy.phantom_io import write_phantoms
from xspine_data.config import ImportParams
from xspine_data.errors import InputError
from xspine_data.manifest import SubjectInput, read_manifest
from xspine_data.stages import import_ct
from xspine_data.store import Store
from xspine_data.store.hashing import DigestCache

PARAMS = ImportParams(spacing_mm=1.0, margin_mm=5.0, ct_smooth_sigma_mm=0.5, mask_smooth_sigma_mm=0.5)


def _import(store, sid, ct, seg, label_map="auto"):
    s = SubjectInput(sid, str(ct), str(seg), "test", label_map, "", 2)
    inputs = import_ct.unit_inputs(s, DigestCache())
    key = import_ct.key_for(PARAMS, inputs)
    rows = import_ct.run(s, PARAMS, inputs, key, store)
    return store.open_object("import", key), rows, inputs


@pytest.mark.parametrize(
    "level,label", [("C1", 1), ("C7", 7), ("T1", 8), ("T12", 19), ("L1", 20), ("L5", 24), ("L6", 25), ("T13", 28)]
)
def test_verse_ids_match_the_published_map(level, label):
    assert VERSE_IDS[level] == label


def test_transitional_levels_follow_their_neighbours():
    assert planned_as("T13") == "T12" and planned_as("L6") == "L5" and planned_as("L1") == "L1"
    assert with_transitional(("T11", "T12", "L1")) == ("T11", "T12", "T13", "L1")
    assert with_transitional(("L4", "L5")) == ("L4", "L5", "L6")
    assert with_transitional(("L1", "L2")) == ("L1", "L2")
    assert len(set(STORE_IDS.values())) == len(STORE_IDS)  # one id per level


def test_totalseg_and_verse_files_give_the_same_world_vertebrae(tmp_path, write_subject, small_phantom):
    """The same phantom as a TotalSegmentator v2 multilabel (LPS) and in VerSe's layout (re-stored RAS):
    the same store labels, the same meshes in world space."""
    ph = small_phantom
    ts_ct, ts_seg = write_subject("ts", ph.ct, ph.labels, ph.affine)
    ct_r, aff_r = flip_to_ras(ph.ct, ph.affine)
    lab_r, _ = flip_to_ras(ph.labels, ph.affine)
    from xspine_data.anatomy.phantom_io import write_verse_subject

    ct_rel, seg_rel = write_verse_subject(tmp_path / "v", "p7", ct_r, lab_r, aff_r, ph.truth)
    st = Store(tmp_path / "s")
    g1, r1, _ = _import(st, "same", ts_ct, ts_seg)
    g2, r2, inputs = _import(st, "same", tmp_path / "v" / ct_rel, tmp_path / "v" / seg_rel)  # auto: by file name
    assert r2["subjects"][0]["label_map"] == "verse" and r2["subjects"][0]["label_map_source"] == "file name"
    assert "centroids" in inputs  # the centroid file beside the mask is part of the key
    np.testing.assert_array_equal(g1["labels"][...], g2["labels"][...])
    assert [r["level"] for r in r2["vertebrae"]] == ["L1", "L2"]
    for lv in ("L1", "L2"):
        _same_vertex_sets(g1[f"meshes/{lv}/vertices"][...], g2[f"meshes/{lv}/vertices"][...])
        # the annotated centroid (from the JSON, axes P, I, R) is the mask's, in world mm
        np.testing.assert_allclose(g2.attrs["centroids"][lv], verse.mask_centroids(ph.labels, ph.affine)[lv], atol=1e-2)
    assert r2["subjects"][0]["notes"] == ""


def _same_vertex_sets(a: np.ndarray, b: np.ndarray, tol: float = 1e-6) -> None:
    """Every vertex of ``a`` has one of ``b`` within ``tol`` mm and back: the same points, in any order."""
    from scipy.spatial import cKDTree

    assert len(a) == len(b) > 100
    assert cKDTree(b).query(a)[0].max() < tol and cKDTree(a).query(b)[0].max() < tol


def test_a_verse_file_written_by_hand_gives_the_totalseg_vertebrae(tmp_path, write_subject, small_phantom):
    """A VerSe subject written here with nibabel alone (not the project's writer): the volume reoriented to
    P, I, R as VerSe stores it, labels renumbered to VerSe's published ids (L1 20, L2 21, the rest 0),
    VerSe's file names, no centroid file. Its import equals the TotalSegmentator file's, meshes compared
    as vertex sets."""
    from xspine_data.anatomy.levels import LABEL_MAPS

    ph = small_phantom
    ts_ct, ts_seg = write_subject("ts", ph.ct, ph.labels, ph.affine)
    trans = nio.ornt_transform(nio.io_orientation(ph.affine), nio.axcodes2ornt(("P", "I", "R")))
    affine = ph.affine @ nio.inv_ornt_aff(trans, ph.labels.shape)
    ct = nio.apply_orientation(ph.ct, trans).astype(np.int16)
    mask = np.zeros(ph.labels.shape, np.uint8)
    for level, verse_id in (("L1", 20), ("L2", 21)):
        mask[ph.labels == LABEL_MAPS["v2"][level]] = verse_id
    mask = nio.apply_orientation(mask, trans).astype(np.uint8)
    assert nib.aff2axcodes(affine) == ("P", "I", "R")
    raw, der = tmp_path / "v" / "rawdata" / "sub-hand", tmp_path / "v" / "derivatives" / "sub-hand"
    raw.mkdir(parents=True)
    der.mkdir(parents=True)
    nib.save(nib.Nifti1Image(ct, affine), raw / "sub-hand_ct.nii.gz")
    nib.save(nib.Nifti1Image(mask, affine), der / "sub-hand_seg-vert_msk.nii.gz")
    st = Store(tmp_path / "s")
    g1, _, _ = _import(st, "same", ts_ct, ts_seg)
    g2, r2, inputs = _import(st, "same", raw / "sub-hand_ct.nii.gz", der / "sub-hand_seg-vert_msk.nii.gz")
    assert r2["subjects"][0]["label_map"] == "verse" and "centroids" not in inputs
    assert [r["level"] for r in r2["vertebrae"]] == ["L1", "L2"]
    np.testing.assert_array_equal(g1["labels"][...], g2["labels"][...])
    for lv in ("L1", "L2"):
        _same_vertex_sets(g1[f"meshes/{lv}/vertices"][...], g2[f"meshes/{lv}/vertices"][...])


def test_centroids_read_against_nibabel_reorientation(tmp_path, small_phantom):
    """A centroid file written by hand from the mask reoriented by nibabel to I, P, L (not by our writer)."""
    ph = small_phantom
    trans = nio.ornt_transform(nio.io_orientation(ph.affine), nio.axcodes2ornt(("I", "P", "L")))
    arr = nio.apply_orientation(ph.labels, trans)
    items = [{"direction": ["I", "P", "L"]}]
    for lv in ("L1", "L2"):
        c = np.argwhere(arr == STORE_IDS[lv]).mean(axis=0)
        items.append({"label": VERSE_IDS[lv], "X": c[0], "Y": c[1], "Z": c[2]})
    items.append({"label": 22, "X": "NaN", "Y": "NaN", "Z": "NaN"})  # skipped, as VerSe's loader does
    path = tmp_path / "x_seg-subreg_ctd.json"
    path.write_text(json.dumps(items))
    got = verse.read_centroids(path, totalseg.Volume(ph.labels, ph.affine, "mask"), "s")
    for lv in ("L1", "L2"):
        want = ph.affine[:3, :3] @ np.argwhere(ph.labels == STORE_IDS[lv]).mean(axis=0) + ph.affine[:3, 3]
        np.testing.assert_allclose(got[lv], want, atol=1e-9)
    assert set(got) == {"L1", "L2"}


def test_a_wrong_centroid_is_noted(tmp_path, small_phantom):
    ph = small_phantom
    from xspine_data.anatomy.phantom_io import write_verse_subject

    ct_rel, seg_rel = write_verse_subject(tmp_path, "p7", ph.ct, ph.labels, ph.affine, ph.truth)
    ctd = verse.centroid_file(tmp_path / seg_rel)
    c = verse.mask_centroids(ph.labels, ph.affine)
    c["L1"] = c["L1"] + np.array([0.0, 0.0, 30.0])  # a label one level off
    verse.write_centroids(ctd, c, ph.affine, ph.labels.shape)
    _, rows, _ = _import(Store(tmp_path / "s"), "p7", tmp_path / ct_rel, tmp_path / seg_rel, "verse")
    import re

    found = re.search(r"L1: annotated centroid ([\d.]+) mm from its mask's", rows["subjects"][0]["notes"])
    assert found and abs(float(found.group(1)) - 30.0) <= 0.5  # the mask's centroid is the voxels', not the spec's


def test_unknown_verse_labels_are_named(tmp_path, small_phantom):
    ph = small_phantom
    from xspine_data.anatomy.phantom_io import write_verse_subject

    ct_rel, seg_rel = write_verse_subject(tmp_path, "p7", ph.ct, ph.labels, ph.affine, ph.truth)
    mask = tmp_path / seg_rel
    img = nib.load(str(mask))
    data = np.asarray(img.dataobj).copy()
    data[0, 0, 0], data[1, 0, 0] = 45, 61  # subregion ids
    nib.save(nib.Nifti1Image(data, img.affine), str(mask))
    with pytest.raises(InputError, match=r"unknown label\(s\) \[45, 61\]") as e:
        _import(Store(tmp_path / "s"), "p7", tmp_path / ct_rel, mask, "verse")
    assert str(mask) in str(e.value) and "p7" in str(e.value)


def test_a_broken_centroid_file_is_one_error(tmp_path, small_phantom):
    ph = small_phantom
    from xspine_data.anatomy.phantom_io import write_verse_subject

    ct_rel, seg_rel = write_verse_subject(tmp_path, "p7", ph.ct, ph.labels, ph.affine, ph.truth)
    ctd = verse.centroid_file(tmp_path / seg_rel)
    ctd.write_text('[{"label": 20, "X": 1, "Y": 2, "Z": 3}]')
    with pytest.raises(InputError, match="direction") as e:
        _import(Store(tmp_path / "s"), "p7", tmp_path / ct_rel, tmp_path / seg_rel, "verse")
    assert str(ctd) in str(e.value)


def test_a_transitional_l6_is_kept_named_and_planned_as_l5(tmp_path):
    """A lumbarised spine: the phantom's L5 labelled L6 (25) in a VerSe mask. It is imported as L6,
    planned with L5's shape model and marked in the vertebrae and trajectories tables."""
    from xspine_data.anatomy.phantom_io import write_verse_subject
    from xspine_data.pipeline import build

    ph = make_phantom(PhantomSpec(seed=31, levels=("L5",), inplane_mm=1.2, slice_mm=2.5))
    labels = ph.labels.copy()
    labels[labels == STORE_IDS["L5"]] = STORE_IDS["L6"]
    ct_rel, seg_rel = write_verse_subject(tmp_path / "in", "lumb", ph.ct, labels, ph.affine, ph.truth)
    assert verse.VERSE_IDS["L6"] in np.unique(np.asarray(nib.load(str(tmp_path / "in" / seg_rel)).dataobj))
    m = write_manifest(
        tmp_path / "m.csv",
        [{"subject": "lumb", "ct": f"in/{ct_rel}", "seg": f"in/{seg_rel}", "label_map": "verse"}],
    )
    res = build(str(m), str(TINY_PIPELINE), str(tmp_path / "store"), until="plan", workers=1)
    assert res.ok, res.record
    v = pd.read_parquet(tmp_path / "store" / "manifests" / "vertebrae.parquet")
    assert v["level"].astype(str).tolist() == ["L6"] and v["planned_as"].astype(str).tolist() == ["L5"]
    assert v["label"].tolist() == [STORE_IDS["L6"]]
    ssm = pd.read_parquet(tmp_path / "store" / "manifests" / "ssm.parquet")
    assert ssm["level"].astype(str).tolist() == ["L5"]
    t = pd.read_parquet(tmp_path / "store" / "manifests" / "trajectories.parquet")
    assert t["level"].astype(str).tolist() == ["L6", "L6"] and set(t["planned_as"].astype(str)) == {"L5"}
    assert (t["ssm_key"] == ssm["key"].iloc[0]).all() and t["accepted"].any()


def test_the_verse_example_manifest_matches_the_writer(tmp_path):
    """manifests/verse-example.csv points where `xspine-data phantom --format verse` writes."""
    ex = pd.read_csv(REPO / "manifests" / "verse-example.csv", dtype=str, keep_default_na=False)
    out = write_phantoms(tmp_path, [PhantomSpec(seed=1, levels=("L1",), inplane_mm=2.0)] * 2, "verse", prefix="verse")
    written = pd.read_csv(out, dtype=str, keep_default_na=False)
    assert ex["subject"].tolist() == written["subject"].tolist() and set(ex["label_map"]) == {"verse"}
    for col in ("ct", "seg"):
        assert [p.removeprefix("../data/verse-example/") for p in ex[col]] == written[col].tolist()
    m = read_manifest(out)
    assert not m.errors and all(s.label_map == "verse" for s in m.subjects)
    assert all(verse.is_verse_mask(s.seg) and verse.centroid_file(s.seg) is not None for s in m.subjects)
