"""The analytic cannula and scene compositing against independent computations."""

import numpy as np

from xspine_data.sim.cannula import CannulaSpec, chord_lengths, voxelise
from xspine_data.sim.materials import MATERIALS
from xspine_data.sim.physics import log_image, mass_attenuation, nist_density, tube_spectrum
from xspine_data.sim.projector import Camera, Volume, intrinsics, line_integrals, look_at
from xspine_data.sim.scene import Scene, material_densities

SPEC = CannulaSpec(outer_diameter_mm=3.0, length_mm=60.0)


def _pose(tip, axis):
    z = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    p = np.eye(4)
    p[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    p[:3, 3] = tip
    return p


def _dense_chord(pose, src, d, spec, step=0.002, reach=400.0):
    """Independent: sample the solid's indicator along the ray."""
    t = np.arange(0.0, reach, step)
    q = (src + t[:, None] * d - pose[:3, 3]) @ pose[:3, :3]
    inside = (
        (q[:, 0] ** 2 + q[:, 1] ** 2 <= (spec.outer_diameter_mm / 2) ** 2)
        & (q[:, 2] <= 0)
        & (q[:, 2] >= -spec.length_mm)
    )
    return inside.sum() * step


def test_chords_in_closed_form_cases():
    pose = _pose([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])  # shaft from z = -60 to the tip at 0
    src = np.array([-200.0, 0.0, -30.0])
    dirs = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    src_off = src + [0.0, 1.0, 0.0]
    assert np.isclose(chord_lengths(pose, src, dirs[:1], SPEC)[0], 3.0)  # through the axis: the diameter
    assert np.isclose(chord_lengths(pose, src_off, dirs[:1], SPEC)[0], 2 * np.sqrt(1.5**2 - 1.0))
    assert chord_lengths(pose, src + [0.0, 2.0, 0.0], dirs[:1], SPEC)[0] == 0.0  # misses
    along = chord_lengths(pose, np.array([0.5, 0.0, -300.0]), np.array([[0.0, 0.0, 1.0]]), SPEC)[0]
    assert np.isclose(along, 60.0)  # parallel to the axis, inside the tube: the length
    assert (
        chord_lengths(pose, np.array([0.0, 0.0, 50.0]), np.array([[0.0, 0.0, 1.0]]), SPEC)[0] == 0.0
    )  # beyond the tip, going away


def test_chords_of_random_rays_match_dense_sampling():
    rng = np.random.default_rng(3)
    pose = _pose([5.0, -3.0, 10.0], [0.3, 1.0, -0.2])
    src = np.array([-100.0, 40.0, 20.0])
    targets = pose[:3, 3] - rng.uniform(-5, 65, 60)[:, None] * pose[:3, 2] + rng.normal(0, 1.2, (60, 3))
    d = targets - src
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    fast = chord_lengths(pose, src, d, SPEC)
    dense = np.array([_dense_chord(pose, src, di, SPEC) for di in d])
    assert (fast > 0).sum() > 20
    assert np.allclose(fast, dense, atol=0.01)


def _scene_inputs():
    """A water-like sphere with a bone block, 0.5 mm voxels."""
    h, n = 0.5, 96
    g = (np.arange(n) - (n - 1) / 2) * h
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    hu = np.where(x**2 + y**2 + z**2 < 20.0**2, 40.0, -1000.0)
    bone = (np.abs(x - 4) < 6) & (np.abs(y) < 8) & (np.abs(z + 3) < 5)
    hu = np.where(bone, 900.0, hu).astype(np.float32)
    mat = np.where(hu < -800, 0, np.where(hu > 350, 2, 1)).astype(np.uint8)
    aff = np.diag([h, h, h, 1.0])
    aff[:3, 3] = g[0]
    cams = {}
    for name, axis, up in (
        ("ap", np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])),
        ("lat", np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])),
    ):
        src = -530.0 * axis
        cams[name] = Camera(intrinsics(1020.0, 0.6, 64, 64), look_at(src, np.zeros(3), up), 64, 64)
    return hu, mat, aff, cams


def test_composited_cannula_matches_a_voxelised_one():
    """Analytic chord on cached anatomy vs a full re-projection of a volume with
    the cannula voxelised as steel (supersampled partial volume): the steel
    line integrals agree within 1 % in sum and the images within 2 % of the
    cannula's contrast (the voxelised rim is the difference)."""
    hu, mat, aff, cams = _scene_inputs()
    spec = tube_spectrum(100.0, 3.0)
    short = CannulaSpec(outer_diameter_mm=3.0, length_mm=25.0)  # wholly inside the 48 mm volume
    pose = _pose([2.0, 3.0, 4.0], [0.2, 1.0, 0.5])
    scene = Scene(Volume.from_ct(hu, mat, aff), cams, spec, short, step_mm=0.25)
    comp = scene.render(pose)
    steel = voxelise(pose, short, aff, hu.shape, supersample=4) * nist_density("steel")
    vol = np.concatenate([material_densities(hu, mat), steel[None]])
    mu = np.stack([mass_attenuation(m, spec.energies_kev) for m in (*MATERIALS, "steel")])
    for name, cam in cams.items():
        L = line_integrals(vol, aff, cam, step_mm=0.25)
        full = log_image(L, mu, spec)
        chord_cm = chord_lengths(pose, cam.source, cam.ray_directions(), short) / 10.0
        assert abs(L[3].sum() - chord_cm.sum() * nist_density("steel")) <= 0.01 * L[3].sum()
        contrast = comp[name] - scene.anatomy(name)
        core = chord_cm > 0.15  # > 1.5 mm of steel: away from the rim
        assert core.sum() > 30
        assert np.median(np.abs(comp[name] - full)[core]) <= 0.02 * np.median(contrast[core])
        clear = (chord_cm == 0) & (L[3] == 0)  # no steel either way: the anatomy alone, identical
        assert np.allclose(comp[name][clear], full[clear], atol=1e-4)


def test_render_without_cannula_is_the_anatomy_and_points_project():
    hu, mat, aff, cams = _scene_inputs()
    scene = Scene(Volume.from_ct(hu, mat, aff), cams, tube_spectrum(100.0, 3.0), SPEC)
    imgs = scene.render(None)
    assert set(imgs) == {"ap", "lat"} and np.array_equal(imgs["ap"], scene.anatomy("ap"))
    uv = scene.project(np.zeros((1, 3)))
    assert np.allclose(uv["ap"], [[31.5, 31.5]]) and np.allclose(uv["lat"], [[31.5, 31.5]])


def test_render_adds_seeded_quantum_noise_only_when_asked():
    hu, mat, aff, cams = _scene_inputs()
    scene = Scene(Volume.from_ct(hu, mat, aff), cams, tube_spectrum(100.0, 3.0), SPEC, photons=1e4)
    clean = scene.render(None)
    assert np.array_equal(clean["ap"], scene.anatomy("ap"))  # no rng: no noise
    a = scene.render(None, np.random.default_rng(5))
    b = scene.render(None, np.random.default_rng(5))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    # Poisson counts N ~ photons * I: the log's error is ~ (N - E N) / E N, so the
    # residual scaled by sqrt(photons * I) has unit spread (delta method)
    z = (a["ap"] - clean["ap"]) * np.sqrt(1e4 * np.exp(-clean["ap"]))
    assert abs(z.mean()) < 0.1 and abs(z.std() - 1.0) < 0.05
