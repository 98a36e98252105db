"""``xspine-data segment``: a phantom's vertebrae segmented back with its masks withheld.

The truth is the phantom's own vertebra masks (never shown to the fit); the shape models are the
default pipeline's packaged ones, built from other phantoms (atlas seeds 9001-9008)."""

import nibabel as nib
import numpy as np
import pytest
from typer.testing import CliRunner

from xspine_data.anatomy import totalseg
from xspine_data.anatomy.levels import STORE_IDS
from xspine_data.anatomy.phantom import PhantomSpec, make_phantom
from xspine_data.cli import app
from xspine_data.config import load_pipeline
from xspine_data.errors import ConfigError, InputError
from xspine_data.segment import Anchor, LevelFit, Segmentation, SegmentParams, refine, segment, voxelise
from xspine_data.stages.ssm import model_for

LEVELS = ("T12", "L1", "L2")


@pytest.fixture(scope="module")
def case():
    ph = make_phantom(PhantomSpec(seed=3, levels=LEVELS, inplane_mm=1.0, fov_mm=130.0))
    models = {lv: model_for(load_pipeline("default"), lv) for lv in LEVELS}
    return ph, models


def _centroid(labels, affine, level):
    return np.argwhere(labels == STORE_IDS[level]).mean(axis=0) @ affine[:3, :3].T + affine[:3, 3]


def _dice(a, b):
    return 2 * np.count_nonzero(a & b) / (np.count_nonzero(a) + np.count_nonzero(b))


def test_voxelise_counts_the_voxel_centres_inside_an_ellipsoid():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=5)
    m.vertices = m.vertices * [10.0, 7.0, 5.0] + [20.0, 20.0, 10.0]
    inside = voxelise(m.vertices, m.faces, (40, 40, 20))
    i, j, k = np.nonzero(np.ones((40, 40, 20), bool))
    truth = ((i - 20) / 10.0) ** 2 + ((j - 20) / 7.0) ** 2 + ((k - 10) / 5.0) ** 2 <= 1.0
    # the mesh is inscribed (a hair inside the ellipsoid): only centres within ~0.01 mm of it differ
    assert np.count_nonzero(inside.ravel() != truth) <= 0.01 * truth.sum()


def test_refine_follows_the_bone_near_the_fit_and_keeps_the_rib_and_soft_tissue_out():
    """A hand-built bone on a 1 mm grid: a box with a 2 mm cortex (500 HU) round marrow (100 HU,
    under the threshold), a rib-like bar 3 mm past it, and a fit one voxel off (shifted in i, short
    of the box at both k faces). Refined, the mask is the box, voxel for voxel: the bone the fit
    missed is taken, the soft tissue it held is dropped, the marrow is kept, the rib is not; an
    anchor given as a mask (``fixed``) is left as it was."""
    hu = np.zeros((44, 40, 40), np.float32)
    box = np.zeros(hu.shape, bool)
    box[10:30, 10:30, 10:30] = True
    hu[box] = 500.0
    hu[12:28, 12:28, 12:28] = 100.0  # marrow
    hu[33:36, 15:25, 15:25] = 500.0  # the rib, 3 voxels past the box's i = 29 face
    fitted = np.zeros(hu.shape, bool)
    fitted[11:31, 10:30, 11:29] = True  # i one too far, k one short at each end
    labels = np.where(fitted, STORE_IDS["L1"], 0).astype(np.uint8)
    fits = {"L1": LevelFit("L1", np.zeros((0, 3)), np.zeros((0, 3), int), np.eye(4), 0.5)}
    out = Segmentation(labels.copy(), np.eye(4), fits)
    refine(out, hu, SegmentParams())
    assert np.array_equal(out.labels == STORE_IDS["L1"], box)
    assert out.fits["L1"].voxels == box.sum()
    kept = Segmentation(labels.copy(), np.eye(4), fits)
    refine(kept, hu, SegmentParams(), fixed="L1")
    assert np.array_equal(kept.labels, labels)


def test_a_phantom_is_segmented_back_from_a_point(case):
    ph, models = case
    ct = totalseg.Volume(ph.ct, ph.affine, "phantom")
    out = segment(ct, Anchor("L1", point=tuple(_centroid(ph.labels, ph.affine, "L1"))), models, LEVELS)
    assert out.kept == list(LEVELS) and not out.left_out
    for lv in LEVELS:
        assert _dice(out.labels == STORE_IDS[lv], ph.labels == STORE_IDS[lv]) >= 0.85, lv


def test_a_cut_anchor_mask_starts_the_walk(case, tmp_path):
    """The volume ends half-way through L2; its mask, cut there, is the anchor."""
    ph, models = case
    z = np.nonzero((ph.labels == STORE_IDS["L2"]).any(axis=(0, 1)))[0]
    cut = slice(int(z[len(z) // 2]), None)  # slices from the middle of L2 upwards (z is superior)
    ct = totalseg.Volume(ph.ct[:, :, cut], ph.affine.copy(), "phantom")
    ct.affine[:3, 3] = ph.affine[:3, :3] @ [0, 0, cut.start] + ph.affine[:3, 3]
    labels = ph.labels[:, :, cut]
    anchor_mask = (labels == STORE_IDS["L2"]).astype(np.uint8)
    path = tmp_path / "L2.nii.gz"
    nib.save(nib.Nifti1Image(anchor_mask, ct.affine), str(path))
    out = segment(ct, Anchor("L2", mask=str(path)), models, LEVELS)
    assert out.kept == list(LEVELS)
    assert np.array_equal(out.labels == STORE_IDS["L2"], anchor_mask.astype(bool))  # written as given
    for lv in ("T12", "L1"):
        assert _dice(out.labels == STORE_IDS[lv], labels == STORE_IDS[lv]) >= 0.85, lv


def test_a_level_the_ct_lacks_is_named_and_the_rest_kept(case):
    """L1's bone replaced by soft tissue: it is left out with its reason and no voxel; T12 is kept."""
    ph, models = case
    hu = ph.ct.copy()
    hu[ph.labels == STORE_IDS["L1"]] = 40
    ct = totalseg.Volume(hu, ph.affine, "phantom")
    out = segment(ct, Anchor("T12", point=tuple(_centroid(ph.labels, ph.affine, "T12"))), models, LEVELS)
    assert out.left_out.get("L1")
    assert "T12" in out.kept
    assert not (out.labels == STORE_IDS["L1"]).any()


def test_levels_past_the_volume_end_are_named_as_such(case):
    """The volume ends half-way through L1: L2 is named as past its end; T12 and the cut L1 are kept."""
    ph, models = case
    z = np.nonzero((ph.labels == STORE_IDS["L1"]).any(axis=(0, 1)))[0]
    cut = slice(int(z[len(z) // 2]), None)  # from the middle of L1 upwards
    ct = totalseg.Volume(ph.ct[:, :, cut], ph.affine.copy(), "phantom")
    ct.affine[:3, 3] = ph.affine[:3, :3] @ [0, 0, cut.start] + ph.affine[:3, 3]
    out = segment(ct, Anchor("T12", point=tuple(_centroid(ph.labels, ph.affine, "T12"))), models, LEVELS)
    assert out.kept == ["T12", "L1"]
    assert "in the volume (its end)" in out.left_out["L2"]


@pytest.mark.parametrize(
    "text, match",
    [
        ("L1", "LEVEL:X,Y,Z or LEVEL:MASK"),
        ("X9:1,2,3", "within T1-L5"),
        ("L1:1,2", "X,Y,Z in mm"),
        ("L1:a,b,c", "X,Y,Z in mm"),
        ("L1:1,2,nan", "X,Y,Z in mm"),
    ],
)
def test_a_bad_anchor_is_a_one_line_error(text, match):
    with pytest.raises(ConfigError, match=match) as e:
        Anchor.parse(text)
    assert "\n" not in str(e.value)


def test_an_anchor_outside_the_volume_or_a_bad_anchor_mask_is_named(case, tmp_path):
    ph, models = case
    ct = totalseg.Volume(ph.ct, ph.affine, "phantom.nii.gz")
    with pytest.raises(InputError, match="lies outside the CT"):
        segment(ct, Anchor("L1", point=(0.0, 0.0, 5000.0)), models, LEVELS)
    with pytest.raises(InputError, match="does not exist"):
        segment(ct, Anchor("L1", mask=str(tmp_path / "none.nii.gz")), models, LEVELS)
    empty = tmp_path / "empty.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros(ph.ct.shape, np.uint8), ph.affine), str(empty))
    with pytest.raises(InputError, match="empty"):
        segment(ct, Anchor("L1", mask=str(empty)), models, LEVELS)
    small = tmp_path / "small.nii.gz"
    nib.save(nib.Nifti1Image(np.ones((5, 5, 5), np.uint8), ph.affine), str(small))
    with pytest.raises(InputError, match="small.nii.gz"):
        segment(ct, Anchor("L1", mask=str(small)), models, LEVELS)
    with pytest.raises(ConfigError, match="among the levels"):
        segment(ct, Anchor("T4", point=(0.0, 0.0, 0.0)), models, LEVELS)


def test_the_cli_writes_what_the_import_reads_as_totalsegmentator(case, tmp_path):
    ph, _ = case
    ct_path, out = tmp_path / "ct.nii.gz", tmp_path / "seg.nii.gz"
    totalseg.write_ct(ct_path, ph.ct, ph.affine)
    x, y, z = _centroid(ph.labels, ph.affine, "L1")
    res = CliRunner().invoke(
        app, ["segment", str(ct_path), "--anchor", f"L1:{x},{y},{z}", "--levels", "T12-L2", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "3 levels written" in res.output
    ct = totalseg.load_volume(ct_path, "s")
    seg = totalseg.read_segmentation(out, ct, "s")
    assert seg.label_map == "v2" and seg.map_source == "header"
    assert sorted(np.unique(seg.labels)) == [0, STORE_IDS["L2"], STORE_IDS["L1"], STORE_IDS["T12"]]
    bad = CliRunner().invoke(app, ["segment", str(ct_path), "--anchor", "L1:0,0", "--out", str(out)])
    assert bad.exit_code != 0 and "X,Y,Z" in bad.output
