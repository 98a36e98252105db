"""Phantom anatomy round the pedicles, measured on the CT and the masks: whole-vertebra extents
against published ranges, the column beyond the requested levels, ribs, bone texture,
osteoporotic subjects, cement, and the import's context head- and footwards and in-plane box."""

import numpy as np
import pytest
from scipy import ndimage

from xspine_data.anatomy.levels import LABEL_MAPS
from xspine_data.anatomy.morphometry import WHOLE_RANGES
from xspine_data.anatomy.phantom import (
    CEMENT_RATE,
    OSTEOPOROSIS_RATE,
    POSTERIOR_CORE_SHARE,
    PhantomSpec,
    column_levels,
    make_phantom,
)
from xspine_data.config import ImportParams
from xspine_data.manifest import SubjectInput
from xspine_data.stages import import_ct
from xspine_data.store import Store
from xspine_data.store.hashing import DigestCache


def _world(ph, idx):
    return idx @ ph.affine[:3, :3].T + ph.affine[:3, 3]


def _index(ph, pts):
    inv = np.linalg.inv(ph.affine)
    return np.rint(np.asarray(pts) @ inv[:3, :3].T + inv[:3, 3]).astype(int)


def _ball(ph, centre, radius):
    """Voxel indices within ``radius`` mm of a world point."""
    c = _index(ph, centre)
    step = np.abs(np.diag(ph.affine)[:3])
    r = np.ceil(radius / step).astype(int)
    grid = np.stack(np.meshgrid(*[np.arange(-k, k + 1) for k in r], indexing="ij"), -1).reshape(-1, 3) + c
    grid = grid[np.all((grid >= 0) & (grid < ph.ct.shape), axis=1)]
    return grid[np.linalg.norm(_world(ph, grid) - centre, axis=1) <= radius]


@pytest.mark.parametrize("levels", [("T1", "T2"), ("T6", "T7"), ("T11", "T12"), ("L1", "L2"), ("L4", "L5")])
def test_whole_vertebra_extents_within_published_ranges(levels):
    """Width (transverse span) and height (articular and spinous processes included) of each
    vertebra's mask in its own frame, within the adult ranges of morphometry.WHOLE_RANGES,
    for two subjects."""
    for seed in (3, 4):
        ph = make_phantom(PhantomSpec(seed=seed, levels=levels, inplane_mm=1.0, slice_mm=1.0, fov_mm=170.0))
        for level in levels:
            lv = ph.truth["levels"][level]
            idx = np.argwhere(ph.labels == LABEL_MAPS["v2"][level])
            q = (_world(ph, idx) - np.array(lv["centre"])) @ np.array(lv["axes"])
            (wlo, whi), (hlo, hhi) = WHOLE_RANGES[level]
            width, height = np.ptp(q[:, 0]) + 1.0, np.ptp(q[:, 2]) + 1.0
            assert wlo <= width <= whi, (seed, level, width)
            assert hlo <= height <= hhi, (seed, level, height)


@pytest.fixture(scope="module")
def thoracic():
    return make_phantom(PhantomSpec(seed=21, levels=("T6", "T7"), inplane_mm=1.5, slice_mm=2.0))


def test_the_column_continues_unmasked_beyond_the_requested_levels(thoracic):
    ph = thoracic
    above, below = column_levels(("T6", "T7"))
    assert above == ["T3", "T4", "T5"] and below == ["T8", "T9", "T10"]
    assert column_levels(("T1",))[0] == ["C5", "C6", "C7"] and column_levels(("L5",))[1] == ["S1"]
    assert set(ph.truth["column"]) == {*above, "T6", "T7", *below} and set(ph.truth["levels"]) == {"T6", "T7"}
    assert set(np.unique(ph.labels)) == {0, LABEL_MAPS["v2"]["T6"], LABEL_MAPS["v2"]["T7"], 79}
    for lv in above + below:
        info = ph.truth["column"][lv]
        vox = _ball(ph, np.array(info["centre"]), info["body_mm"][2] / 2 + 1.0)
        hu = ph.ct[tuple(vox.T)]
        assert hu.max() > 400 and np.median(hu) > 0, lv  # bone (cancellous, endplates) where the body is
        assert not np.any(np.isin(ph.labels[tuple(vox.T)], list(LABEL_MAPS["v2"].values()))), lv
    # the volume ends beyond the last context body, so a view of T6 or T7 never sees it
    z = _world(ph, np.array([[0, 0, 0], np.array(ph.ct.shape) - 1]))[:, 2]
    z_lev = [ph.truth["column"][lv]["centre"][2] for lv in ("T6", "T7")]
    assert z.max() - max(z_lev) > 75 and min(z_lev) - z.min() > 75


def test_ribs_lie_beside_the_thoracic_vertebrae_unmasked(thoracic):
    """In the axial slice through T6's body: unmasked bone left and right of the spine, behind and
    beside the body (rib heads, necks, angles) and round the thorax (shafts): several separate
    cross-sections per side. A lumbar phantom has none at L3."""
    ph = thoracic

    def rib_sections(ph, level):
        c = np.array(ph.truth["levels"][level]["centre"])
        k = _index(ph, c)[2]
        sl = (ph.ct[:, :, k] > 350) & (ph.labels[:, :, k] == 0)
        ij = np.argwhere(np.ones(sl.shape, bool))
        x = _world(ph, np.c_[ij, np.full(len(ij), k)])[:, 0].reshape(sl.shape)
        counts = []
        for side in (-1, 1):
            part = sl & (side * (x - c[0]) > 25.0)
            counts.append(ndimage.label(part)[1])
        return counts

    assert min(rib_sections(ph, "T6")) >= 2
    lumbar = make_phantom(PhantomSpec(seed=21, levels=("L3", "L4"), inplane_mm=1.5, slice_mm=2.0))
    assert max(rib_sections(lumbar, "L3")) == 0


def test_cancellous_bone_is_textured_and_anisotropic():
    """In the core of a vertebral body at 0.5 mm: the HU spread is a sizeable share of the mean
    (trabecular texture, not one value plus scanner noise), and neighbouring voxels agree more
    along the superior axis than across it (vertical trabeculae)."""
    ph = make_phantom(PhantomSpec(seed=5, levels=("L2",), inplane_mm=0.5, slice_mm=0.5, fov_mm=110.0))
    lv = ph.truth["levels"]["L2"]
    c, (w, d, h) = np.array(lv["centre"]), lv["body_mm"]
    lo, hi = _index(ph, c - [0.25 * w, 0.25 * d, 0.3 * h]), _index(ph, c + [0.25 * w, 0.25 * d, 0.3 * h])
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    core = ph.ct[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]].astype(float)
    assert 0.12 < core.std() / core.mean() < 0.6, (core.mean(), core.std())
    z = core - core.mean()

    def corr(axis, lag=2):
        a, b = np.moveaxis(z, axis, 0)[:-lag], np.moveaxis(z, axis, 0)[lag:]
        return float((a * b).mean() / z.var())

    assert corr(2) > corr(0) + 0.1 and corr(2) > corr(1) + 0.1


def _body_wall(ph, level):
    """(width at half maximum mm, peak over the marrow HU) of the body's wall along 9 rays from
    the body centre through its anterior half, at mid-height, sampled every 0.1 mm."""
    from scipy import ndimage

    col = ph.truth["column"][level]
    c, ax = np.array(col["centre"]), np.array(col["axes"])
    inv = np.linalg.inv(ph.affine)
    s = np.arange(0.0, 40.0, 0.1)
    out = []
    for angle in np.deg2rad(np.arange(-60, 61, 15)):
        pts = c + s[:, None] * (np.cos(angle) * ax[:, 1] + np.sin(angle) * ax[:, 0])
        prof = ndimage.map_coordinates(ph.ct.astype(float), (np.c_[pts, np.ones(len(s))] @ inv.T)[:, :3].T, order=1)
        marrow, k = np.median(prof[: len(s) * 3 // 10]), int(np.argmax(prof))
        above = prof >= marrow + (prof[k] - marrow) / 2
        a, b = k, k
        while a > 0 and above[a - 1]:
            a -= 1
        while b < len(s) - 1 and above[b + 1]:
            b += 1
        out.append((s[b] - s[a] + 0.1, prof[k] - marrow))
    return np.array(out)


def test_the_vertebral_body_has_a_thin_shell():
    """At 0.5 mm, the body's cortical shell (0.2-0.6 mm, ``BODY_CORTEX_MM``) is thinner than a
    clinical voxel: across its anterior half the wall is under 0.85 mm wide at half maximum and
    stands under 600 HU above the marrow (a posterior elements' 0.9-1.4 mm cortex there would
    measure ~1-1.1 mm and ~700-780 HU), in a normal and an osteoporotic subject."""
    kinds = set()
    for seed in (5, 6):
        ph = make_phantom(PhantomSpec(seed=seed, levels=("L2",), inplane_mm=0.5, slice_mm=0.5, fov_mm=110.0))
        kinds.add(ph.truth["subject"]["osteoporotic"])
        wall = _body_wall(ph, "L2")
        assert wall[:, 0].mean() < 0.85 and wall[:, 1].mean() < 600, (seed, wall.mean(axis=0))
        assert wall[:, 1].min() > 150  # a shell all the same
    assert kinds == {True, False}


def test_the_posterior_elements_core_is_denser_than_the_body_marrow():
    """At 0.5 mm, the pedicle's core at its isthmus (within 1 mm of the axis) is denser than the
    body's marrow (a 4 mm ball at the body's centre) by about the subject's share
    (``POSTERIOR_CORE_SHARE``) of the gap to the cortex (the vertebra's 99.5th HU percentile),
    in a normal and an osteoporotic subject."""
    kinds = set()
    for seed in (5, 6):
        ph = make_phantom(PhantomSpec(seed=seed, levels=("T8",), inplane_mm=0.5, slice_mm=0.5, fov_mm=110.0))
        kinds.add(ph.truth["subject"]["osteoporotic"])
        share = ph.truth["subject"]["posterior_core"]
        lv = ph.truth["levels"]["T8"]
        body = np.median(ph.ct[tuple(_ball(ph, np.array(lv["centre"]), 4.0).T)])
        cortex = np.percentile(ph.ct[ph.labels == LABEL_MAPS["v2"]["T8"]], 99.5)
        core = np.mean(
            [np.median(ph.ct[tuple(_ball(ph, np.array(p["isthmus_centre"]), 1.0).T)]) for p in lv["pedicles"].values()]
        )
        measured = (core - body) / (cortex - body)
        assert POSTERIOR_CORE_SHARE[0] - 0.08 < measured < POSTERIOR_CORE_SHARE[1] + 0.08, (seed, measured, share)
    assert kinds == {True, False}


def _wall_peak(ph, pedicle) -> float:
    """Median over 24 directions round a pedicle's isthmus of the peak HU from its axis out to 1.6
    of its half-width and half-height (the wall as the CT shows it)."""
    from scipy import ndimage as ndi

    c, d = np.array(pedicle["isthmus_centre"]), np.array(pedicle["direction"])
    u = np.cross(d, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    hw, hh = pedicle["isthmus_width_mm"] / 2, pedicle["isthmus_height_mm"] / 2
    inv = np.linalg.inv(ph.affine)
    ts = np.linspace(0.3, 1.6, 40)[:, None]
    peaks = []
    for a in np.linspace(0.0, 2 * np.pi, 24, endpoint=False):
        pts = c + ts * (np.cos(a) * hw * u + np.sin(a) * hh * v)
        peaks.append(ndi.map_coordinates(ph.ct.astype(np.float32), (pts @ inv[:3, :3].T + inv[:3, 3]).T, order=1).max())
    return float(np.median(peaks))


def test_the_posterior_elements_wall_shows_its_share_of_the_cortical_hu(monkeypatch):
    """The same subject at 0.5 mm built with the posterior elements' cortex at 0.7 and at 1.0 of
    the cortical HU (``POSTERIOR_CORTEX_SCALE`` pinned; the draw consumes its stream alike): the
    pedicle wall's peak over the body's marrow shrinks as (0.7 C - m) / (C - m), within 0.05, and
    nothing of the body changes."""
    from xspine_data.anatomy import phantom

    spec = PhantomSpec(seed=11, levels=("T8",), inplane_mm=0.5, slice_mm=0.5, fov_mm=110.0)
    built = {}
    for k in (0.7, 1.0):
        monkeypatch.setattr(phantom, "POSTERIOR_CORTEX_SCALE", (k, k))
        built[k] = make_phantom(spec)
    assert built[0.7].truth["subject"]["posterior_cortex"] == pytest.approx(0.7)
    lv = built[1.0].truth["levels"]["T8"]
    ball = tuple(_ball(built[1.0], np.array(lv["centre"]), 4.0).T)
    marrow = float(np.median(built[1.0].ct[ball]))
    assert np.array_equal(built[0.7].ct[ball], built[1.0].ct[ball])
    C = built[1.0].truth["subject"]["hu_cortical"]
    want = (0.7 * C - marrow) / (C - marrow)
    for pedicle in lv["pedicles"].values():
        got = (_wall_peak(built[0.7], pedicle) - marrow) / (_wall_peak(built[1.0], pedicle) - marrow)
        assert got == pytest.approx(want, abs=0.05)


def test_osteoporotic_subjects_and_cement_come_at_their_rates():
    """Over 40 coarse subjects: about OSTEOPOROSIS_RATE of them have a cancellous core below
    127 HU (measured in the CT), the others above; cemented neighbouring levels come at about
    CEMENT_RATE, each unmasked and denser than any bone (>= 2000 HU in the body)."""
    cores, flags, cemented = [], [], 0
    for seed in range(40):
        ph = make_phantom(PhantomSpec(seed=seed, levels=("T12", "L1"), inplane_mm=2.0, slice_mm=2.0, fov_mm=120.0))
        vox = _ball(ph, np.array(ph.truth["levels"]["L1"]["centre"]), 5.0)
        cores.append(float(np.median(ph.ct[tuple(vox.T)])))
        flags.append(ph.truth["subject"]["osteoporotic"])
        for info in ph.truth["column"].values():
            if info["cement"]:
                cemented += 1
                assert not info["masked"]
                vox = _ball(ph, np.array(info["centre"]) + 0.15 * info["body_mm"][1] * np.array(info["axes"])[:, 1], 4)
                assert np.max(ph.ct[tuple(vox.T)]) >= 2000
    cores, flags = np.array(cores), np.array(flags)
    assert np.all(cores[flags] < 127) and np.all(cores[~flags] > 127)
    assert abs(flags.mean() - OSTEOPOROSIS_RATE) < 0.2
    assert 0 < cemented <= 40 * CEMENT_RATE * 2.5


def _import_grids(tmp_path, **variants) -> dict:
    """name -> (shape, affine) of one small phantom's stored CT, imported with each variant's
    extra ImportParams."""
    st = Store(tmp_path / "s")
    s = SubjectInput("p", "phantom:seed=2,levels=T11-T12,inplane=1.5,slice=2.0", None, "test", "auto", "", 2)
    inputs = import_ct.unit_inputs(s, DigestCache())
    out = {}
    for name, extra in variants.items():
        params = ImportParams(spacing_mm=1.5, margin_mm=5.0, **extra)
        key = import_ct.key_for(params, inputs)
        import_ct.run(s, params, inputs, key, st)
        g = st.open_object("import", key)
        out[name] = (np.array(g["ct"].shape), np.array(g.attrs["affine"]))
    return out


def test_import_context_reaches_head_and_footwards(tmp_path):
    """context_mm widens the stored CT along the superior axis only, by that much each way."""
    grids = _import_grids(tmp_path, tight={}, context={"context_mm": 30.0})
    (a, aff_a), (b, aff_b) = grids["tight"], grids["context"]
    np.testing.assert_array_equal(a[:2], b[:2])
    assert (b[2] - a[2]) * 1.5 == pytest.approx(60.0, abs=3.1)
    assert aff_a[2, 3] - aff_b[2, 3] == pytest.approx(30.0, abs=1.6)
    assert "context_mm" not in ImportParams().to_dict()  # stores built before it keep their keys


def test_import_box_widens_the_crop_in_plane_only(tmp_path):
    """box_mm makes the stored CT at least that wide left-right and front-back round the kept
    vertebrae (within the image), and leaves its height alone; 0 leaves the store keys alone."""
    out = {}
    for name, (shape, affine) in _import_grids(tmp_path, tight={}, box={"box_mm": 150.0}).items():
        lo = affine[:3, 3]
        hi = lo + affine[:3, :3] @ (shape - 1)
        out[name] = (shape, np.minimum(lo, hi), np.maximum(lo, hi))
    (a, alo, ahi), (b, blo, bhi) = out["tight"], out["box"]
    assert a[2] == b[2]
    assert np.all((ahi - alo)[:2] < 120.0)  # a tight crop round two vertebrae
    centre = (alo + ahi) / 2
    assert bhi[0] - blo[0] >= 150.0 - 1.5 and abs((blo[0] + bhi[0]) / 2 - centre[0]) <= 1.5
    # front-back: 75 mm forward of the centre; backward as far as the image goes (the phantom's
    # volume ends a few mm behind its skin)
    assert bhi[1] == pytest.approx(centre[1] + 75.0, abs=1.5)
    assert blo[1] < alo[1] - 10.0
    assert "box_mm" not in ImportParams().to_dict()
