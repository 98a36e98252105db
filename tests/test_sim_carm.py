"""C-arm views and crops: geometry, symmetry of the AP view, superimposed pedicles in LAT."""

import numpy as np

from xspine_data.anatomy.phantom import PhantomSpec, make_phantom
from xspine_data.sim.carm import CarmParams, carm_views, crop_camera, random_offsets, view_axes
from xspine_data.sim.materials import assign_materials
from xspine_data.sim.projector import line_integrals
from xspine_data.sim.scene import material_densities


def _phantom_views(px=128):
    ph = make_phantom(PhantomSpec(seed=5, levels=("L1",), inplane_mm=1.0, slice_mm=1.5, fov_mm=160.0))
    t = ph.truth["levels"]["L1"]
    axes = np.array(t["axes"])
    left, right = (np.array(t["pedicles"][s]["direction"]) for s in ("left", "right"))
    ap, lat = view_axes(left, right, axes[:, 0])
    p = CarmParams(image_px=px, detector_mm=160.0)
    cams = carm_views(np.array(t["centre"]), ap, lat, axes[:, 2], p)
    return ph, t, cams


def test_views_follow_the_clinical_geometry():
    _, t, cams = _phantom_views()
    centre = np.array(t["centre"])
    for cam in cams.values():
        assert np.isclose(np.linalg.norm(cam.source - centre), 530.0)
        assert np.allclose(cam.project(centre[None])[0], [63.5, 63.5])
    ap_dir = centre - cams["ap"].source
    lat_dir = centre - cams["lat"].source
    assert abs(ap_dir @ lat_dir) < 1e-6 and ap_dir @ np.array(t["axes"])[:, 1] > 0  # AP: posterior source


def test_ap_is_mirror_symmetric_and_lat_superimposes_the_pedicles():
    ph, t, cams = _phantom_views()
    mat = assign_materials(ph.ct, ph.labels > 0, -800.0, 350.0)
    dens = material_densities(ph.ct, mat)
    # the masked vertebra's bone only: the torso's bowel gas is placed at random, and the unmasked context
    # vertebrae and ribs round it each have their own small rotations, so they are not mirrored exactly
    ap = line_integrals(dens[2] * (ph.labels == 31), ph.affine, cams["ap"], step_mm=1.0)  # 31: L1 (v2)
    mirrored = ap[:, ::-1]
    win = (slice(24, 104), slice(24, 104))
    a, b = ap[win] - ap[win].mean(), mirrored[win] - mirrored[win].mean()
    assert (a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()) > 0.98
    ist = np.array([t["pedicles"][s]["isthmus_centre"] for s in ("left", "right")])
    # off the central ray the cone beam shows the near and far pedicle with some parallax
    # (~2 px here); centred on the pedicles, a true lateral puts one on the other
    axes = np.array(t["axes"])
    left, right = (np.array(t["pedicles"][s]["direction"]) for s in ("left", "right"))
    ap, lat = view_axes(left, right, axes[:, 0])
    on_pedicles = carm_views(ist.mean(axis=0), ap, lat, axes[:, 2], CarmParams(image_px=128, detector_mm=160.0))["lat"]
    uv = on_pedicles.project(ist)
    assert np.linalg.norm(uv[0] - uv[1]) < 0.5
    assert np.linalg.norm(np.subtract(*cams["lat"].project(ist))) < 4.0
    uv_ap = cams["ap"].project(ist)
    assert abs(uv_ap[0, 1] - uv_ap[1, 1]) < 1.0 and abs((uv_ap[0, 0] + uv_ap[1, 0]) / 2 - 63.5) < 1.0


def test_crop_window_is_rendered_finer_and_projects_consistently():
    _, t, cams = _phantom_views()
    centre = np.array(t["centre"])
    box = centre + np.array([[a, b, c] for a in (-20, 20) for b in (-25, 15) for c in (-12, 12)], float)
    crop = crop_camera(cams["ap"], box, 128, 5.0, 530.0)
    uv = crop.project(box)
    assert uv.min() > -0.5 and uv.max() < 127.5  # the vertebra fills the crop
    assert crop.K[0, 0] > 1.5 * cams["ap"].K[0, 0]  # a finer pitch, not an upscale
    # with no margin the extreme points touch the crop's edges (pixel edges at -0.5 and crop_px - 0.5)
    tight = crop_camera(cams["ap"], box, 64, 0.0, 530.0)
    uv = tight.project(box)
    span = np.ptp(uv, axis=0)
    wide = int(np.argmax(span))
    assert abs(uv[:, wide].min() + 0.5) < 1e-6 and abs(uv[:, wide].max() - 63.5) < 1e-6
    # and a world point lands on the same detector spot in both cameras: u_full = u0 + (u_crop + 0.5) s
    p = centre + np.array([3.0, -4.0, 5.0])
    u_full, u_crop = cams["ap"].project(p[None])[0], crop.project(p[None])[0]
    s = cams["ap"].K[0, 0] / crop.K[0, 0]
    q = p + np.array([-6.0, 2.0, -7.0])
    assert np.allclose(cams["ap"].project(q[None])[0] - u_full, (crop.project(q[None])[0] - u_crop) * s, atol=1e-6)


def test_random_offsets_are_within_limits_and_seeded():
    p = CarmParams()
    a = random_offsets(np.random.default_rng(1), p)
    b = random_offsets(np.random.default_rng(1), p)
    assert a == b
    for o in a.values():
        assert abs(np.rad2deg(o["angle_rad"])) <= 5.0 and np.all(np.abs(o["shift_mm"]) <= 25.0)
