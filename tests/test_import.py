"""Stage import: orientation independence, resampling, meshes, materials."""

import numpy as np
import pytest
import trimesh
from helpers import flip_to_ras

from xspine_data.anatomy.levels import LABEL_MAPS
from xspine_data.config import ImportParams
from xspine_data.geometry.mesh import mask_to_mesh
from xspine_data.geometry.resample import Grid, resample
from xspine_data.manifest import SubjectInput
from xspine_data.stages import import_ct
from xspine_data.store import Store
from xspine_data.store.hashing import DigestCache

PARAMS = ImportParams(spacing_mm=1.0, margin_mm=5.0, ct_smooth_sigma_mm=0.5, mask_smooth_sigma_mm=0.5)


def _import(store, sid, ct, seg=None, params=PARAMS):
    s = SubjectInput(sid, str(ct), None if seg is None else str(seg), "test", "auto", "", 2)
    inputs = import_ct.unit_inputs(s, DigestCache())
    key = import_ct.key_for(params, inputs)
    rows = import_ct.run(s, params, inputs, key, store)
    return store.open_object("import", key), rows


def test_lps_and_ras_files_give_the_same_world_meshes(tmp_path, write_subject, small_phantom):
    ph = small_phantom
    lps = write_subject("lps", ph.ct, ph.labels, ph.affine)
    ct_r, lab_r = flip_to_ras(ph.ct, ph.affine)[0], flip_to_ras(ph.labels, ph.affine)[0]
    ras = write_subject("ras", ct_r, lab_r, flip_to_ras(ph.ct, ph.affine)[1])
    st = Store(tmp_path / "s")
    g1, r1 = _import(st, "same", *lps)
    g2, r2 = _import(st, "same", *ras)
    assert r1["subjects"][0]["source_orientation"] == "LPS" and r2["subjects"][0]["source_orientation"] == "RAS"
    np.testing.assert_array_equal(g1["ct"][...], g2["ct"][...])
    np.testing.assert_array_equal(g1["labels"][...], g2["labels"][...])
    for lv in ("L1", "L2"):
        v1, v2 = g1[f"meshes/{lv}/vertices"][...], g2[f"meshes/{lv}/vertices"][...]
        np.testing.assert_allclose(np.sort(v1, axis=0), np.sort(v2, axis=0), atol=1e-6)


def test_phantom_uri_import_meshes(tmp_path):
    st = Store(tmp_path / "s")
    g, rows = _import(st, "p", "phantom:seed=2,levels=L1-L2,inplane=1.0")
    assert g.attrs["levels"] == ["L1", "L2"] and g["ct"].dtype == np.int16
    affine = np.array(g.attrs["affine"])
    np.testing.assert_allclose(np.diag(affine)[:3], [1.0, 1.0, 1.0])
    for r in rows["vertebrae"]:
        assert r["watertight"]
        assert r["mesh_volume_ml"] == pytest.approx(r["volume_ml"], rel=0.03)
        mesh = trimesh.Trimesh(g[f"meshes/{r['level']}/vertices"][...], g[f"meshes/{r['level']}/faces"][...])
        assert mesh.is_watertight and mesh.volume > 0
        # the mesh sits where the mask is: its centroid agrees with the mask centroid
        np.testing.assert_allclose(mesh.center_mass, r["centroid_mm"], atol=1.0)
    labels, mats = g["labels"][...], g["materials"][...]
    assert set(np.unique(labels)) == {0, LABEL_MAPS["v2"]["L1"], LABEL_MAPS["v2"]["L2"]}
    assert np.all(mats[labels > 0] == 2)  # every vertebra voxel is bone


def test_resample_linear_ramp_is_exact():
    """Trilinear resampling reproduces a linear function of world position exactly."""
    aff = np.array([[-0.7, 0, 0, 30.0], [0, -0.7, 0, 20.0], [0, 0, 2.5, -10.0], [0, 0, 0, 1]])
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in (60, 50, 12)], indexing="ij"), -1)
    world = ijk @ aff[:3, :3].T + aff[:3, 3]
    f = lambda p: 2.0 * p[..., 0] - 0.5 * p[..., 1] + 3.0 * p[..., 2]  # noqa: E731
    grid = Grid.covering([0.0, -10.0, -5.0], [18.0, 10.0, 12.0], 0.5)
    out = resample(f(world).astype(np.float32), aff, grid)
    centres = np.stack(
        np.meshgrid(*[grid.origin[i] + grid.spacing * np.arange(grid.shape[i]) for i in range(3)], indexing="ij"), -1
    )
    np.testing.assert_allclose(out, f(centres), atol=1e-3)


def test_sphere_mesh_volume_is_analytic():
    """A voxelised sphere of radius 10 mm meshes to 4/3 pi r^3 within 2 %."""
    s, r = 0.5, 10.0
    x = (np.arange(50) - 24.5) * s
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    mask = X**2 + Y**2 + Z**2 <= r**2
    aff = np.diag([s, s, s, 1.0])
    aff[:3, 3] = x[0]
    m = mask_to_mesh(mask, aff)
    assert m.watertight
    assert m.volume_mm3 == pytest.approx(4 / 3 * np.pi * r**3, rel=0.02)
    assert np.abs(np.linalg.norm(m.vertices, axis=1) - r).max() < 0.6


def test_mesh_drops_fragments():
    mask = np.zeros((20, 20, 20), bool)
    mask[2:10, 2:10, 2:10] = True
    mask[15, 15, 15] = True
    m = mask_to_mesh(mask, np.eye(4))
    assert m.dropped_voxels == 1 and m.kept.sum() == 512


def test_crop_keeps_only_configured_levels(tmp_path):
    st = Store(tmp_path / "s")
    params = ImportParams(spacing_mm=1.5, levels="L2", margin_mm=5.0)
    g, rows = _import(st, "p", "phantom:seed=2,levels=L1-L2,inplane=1.0", params=params)
    assert g.attrs["levels"] == ["L2"] and [r["level"] for r in rows["vertebrae"]] == ["L2"]
    assert set(np.unique(g["labels"][...])) == {0, LABEL_MAPS["v2"]["L2"]}


def test_stray_voxels_do_not_grow_the_crop(tmp_path, write_subject, small_phantom):
    """Two stray L1 voxels in opposite corners: same crop, not truncated, fragments counted."""
    ph = small_phantom
    st = Store(tmp_path / "s")
    _, clean = _import(st, "clean", *write_subject("clean", ph.ct, ph.labels, ph.affine))
    noisy_labels = ph.labels.copy()
    noisy_labels[1, 1, 1] = noisy_labels[-2, -2, -2] = LABEL_MAPS["v2"]["L1"]
    _, noisy = _import(st, "noisy", *write_subject("noisy", ph.ct, noisy_labels, ph.affine))
    assert noisy["subjects"][0]["shape"] == clean["subjects"][0]["shape"]
    l1 = next(r for r in noisy["vertebrae"] if r["level"] == "L1")
    assert not l1["truncated"]
    assert l1["dropped_fragment_ml"] == pytest.approx(2 * 1.0 * 1.0 * 2.5 / 1000)


def test_only_a_sliver_is_an_error(tmp_path, write_subject, small_phantom):
    from xspine_data.errors import InputError

    ph = small_phantom
    labels = np.zeros_like(ph.labels)
    labels[50, 50, 10] = LABEL_MAPS["v2"]["L1"]
    ct, seg = write_subject("sliver", ph.ct, labels, ph.affine)
    with pytest.raises(InputError, match="large enough to mesh") as e:
        _import(Store(tmp_path / "s"), "sliver", ct, seg)
    assert str(seg) in str(e.value)


@pytest.mark.parametrize("orientation", ["LPS", "RAS"])
def test_a_bead_lands_at_its_world_position(tmp_path, write_subject, small_phantom, orientation):
    """A bright bead placed on the patient's left, anterior of L1, is found at the same
    world point (RAS mm) after import: catches any flipped or shifted axis."""
    ph = small_phantom
    ct, labels, affine = ph.ct.copy(), ph.labels, ph.affine
    if orientation == "RAS":
        (ct, affine), labels = flip_to_ras(ct, affine), flip_to_ras(labels, affine)[0]
    target = np.array(ph.truth["levels"]["L1"]["centre"]) + [-20.0, 12.0, 3.0]  # left, anterior, superior
    ijk = np.rint(np.linalg.inv(affine)[:3] @ np.r_[target, 1.0]).astype(int)
    # 3 voxels a side at the top of the CT range, so that smoothing leaves it brighter than
    # anything a phantom holds (cement: 2600 HU); its centre is the bead
    ct[tuple(slice(i - 1, i + 2) for i in ijk)] = 3071
    bead = affine[:3] @ np.r_[ijk, 1.0]  # the centre voxel's centre
    g, _ = _import(Store(tmp_path / "s"), f"bead-{orientation}", *write_subject(orientation, ct, labels, affine))
    hu = g["ct"][...]
    peak = np.array(np.unravel_index(np.argmax(hu), hu.shape))
    found = np.array(g.attrs["affine"])[:3] @ np.r_[peak, 1.0]
    assert np.linalg.norm(found - bead) <= 1.0 + 1e-6  # within one output voxel
