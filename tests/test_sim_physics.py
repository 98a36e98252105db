"""X-ray physics and the cone-beam projector against closed forms."""

import numpy as np
import pytest

from xspine_data.sim.physics import (
    Spectrum,
    density_from_hu,
    intensity,
    log_image,
    mass_attenuation,
    nist_density,
    tube_spectrum,
)
from xspine_data.sim.projector import Camera, intrinsics, line_integrals, look_at

H = 1.0  # voxel size, mm
N = 80


def _grid(h=H, n=N):
    g = (np.arange(n) - (n - 1) / 2) * h
    return np.meshgrid(g, g, g, indexing="ij")


def _affine(h=H, n=N):
    a = np.diag([h, h, h, 1.0])
    a[:3, 3] = -(n - 1) / 2 * h
    return a


def _ramp(sdf, h=H):
    """Partial-volume indicator: a one-voxel linear ramp across the surface (its 0.5 level is the surface)."""
    return np.clip(0.5 - sdf / h, 0.0, 1.0).astype(np.float32)


def _camera(direction, up=(0.0, 0.0, 1.0), size=48, pixel_mm=1.0, iso=np.zeros(3)):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    src = iso - 530.0 * d
    return Camera(intrinsics(1020.0, pixel_mm, size, size), look_at(src, iso, np.asarray(up)), size, size)


def _chords(cam, inside_length):
    """Analytic path length per pixel from a function of (source, unit direction) arrays."""
    return inside_length(cam.source, cam.ray_directions())


def _box_length(lo, hi):
    def f(src, d):
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (lo - src) / d, (hi - src) / d
        t0 = np.nanmax(np.minimum(a, b), axis=-1)
        t1 = np.nanmin(np.maximum(a, b), axis=-1)
        return np.maximum(t1 - t0, 0.0)

    return f


def _sphere_length(c, r):
    def f(src, d):
        v = c - src
        t = np.einsum("...k,k->...", d, v)
        dist2 = np.einsum("k,k->", v, v) - t**2
        return 2.0 * np.sqrt(np.maximum(r * r - dist2, 0.0))

    return f


def _cylinder_length(r):
    """Infinite cylinder along z through the origin."""

    def f(src, d):
        sx, sy, dx, dy = src[0], src[1], d[..., 0], d[..., 1]
        a = dx * dx + dy * dy
        b = 2 * (sx * dx + sy * dy)
        c = sx * sx + sy * sy - r * r
        disc = np.maximum(b * b - 4 * a * c, 0.0)
        return np.sqrt(disc) / a

    return f


def _compare(integral_cm, truth_mm, min_mm):
    ok = truth_mm > min_mm
    rel = np.abs(integral_cm[ok] * 10.0 - truth_mm[ok]) / truth_mm[ok]
    return ok.sum(), rel.max()


def test_line_integrals_through_a_box_equal_the_path_lengths():
    """Rays through the two y faces, away from edges (where voxelisation rounds the box)."""
    x, y, z = _grid()
    half = np.array([15.0, 10.0, 20.0])
    sdf = np.max(np.stack([np.abs(x) - half[0], np.abs(y) - half[1], np.abs(z) - half[2]]), axis=0)
    cam = _camera([0.05, 1.0, 0.03])
    li = line_integrals(_ramp(sdf), _affine(), cam, step_mm=0.25)
    truth = _chords(cam, _box_length(-half, half))
    d, src = cam.ray_directions(), cam.source
    faces = [src + ((sy - src[1]) / d[..., 1])[..., None] * d for sy in (-half[1], half[1])]
    clear = np.all([(np.abs(p[..., 0]) < half[0] - 2) & (np.abs(p[..., 2]) < half[2] - 2) for p in faces], axis=0)
    rel = np.abs(li * 10.0 - truth)[clear] / truth[clear]
    assert clear.sum() > 1000 and rel.max() <= 0.005, rel.max()


def test_line_integrals_through_a_sphere_equal_the_chords():
    h, n = 0.5, 110
    x, y, z = _grid(h, n)
    c, r = np.array([3.0, -2.0, 1.0]), 20.0
    sdf = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - r
    cam = _camera([1.0, 0.4, -0.3], size=56)
    li = line_integrals(_ramp(sdf, h), _affine(h, n), cam, step_mm=0.2)
    n_ok, err = _compare(
        li, _chords(cam, _sphere_length(c, r)), 1.5 * r
    )  # rays within 0.66 R of the centre: not grazing
    assert n_ok > 500 and err <= 0.005, err


def test_line_integrals_through_a_cylinder_equal_the_chords():
    h, n = 0.5, 100
    x, y, z = _grid(h, n)
    sdf = np.maximum(np.hypot(x, y) - 18.0, np.abs(z) - 24.0)
    cam = _camera([1.0, 0.5, 0.0], size=40, pixel_mm=0.8)  # rays across the axis, within its length
    li = line_integrals(_ramp(sdf, h), _affine(h, n), cam, step_mm=0.2)
    n_ok, err = _compare(li, _chords(cam, _cylinder_length(18.0)), 18.0)
    assert n_ok > 400 and err <= 0.005, err


def test_monochromatic_image_is_beer_lambert_in_closed_form():
    mono = Spectrum(np.array([60.0]), np.array([1.0]))
    mu = mass_attenuation("bone", mono.energies_kev)[None]  # (1, 1) cm^2/g
    L = np.linspace(0.0, 8.0, 17)[None]  # g/cm^2
    assert np.allclose(intensity(L, mu, mono), np.exp(-mu[0, 0] * L[0]), rtol=1e-12)
    assert np.allclose(log_image(L, mu, mono), mu[0, 0] * L[0])


def test_polychromatic_water_hardens_the_beam():
    spec = tube_spectrum(100.0, 3.0)
    mu = mass_attenuation("water", spec.energies_kev)[None]
    t = np.array([1.0, 2.0, 5.0, 10.0, 20.0, 30.0])  # cm of water (1 g/cm^3)
    mu_eff = log_image(t[None] * nist_density("water"), mu, spec) / t
    assert np.all(np.diff(mu_eff) < 0)  # the mean energy rises with depth: effective mu falls
    # bounded by the spectrum's extremes, and near water's mu at ~50-60 keV for thin water
    assert mu.min() < mu_eff[-1] < mu_eff[0] < mu.max()
    assert 0.18 < mu_eff[0] < 0.30


def test_spectrum_and_attenuation_data_are_physical():
    spec = tube_spectrum(100.0, 3.0)
    assert spec.energies_kev.max() < 100.0 and spec.fluence.sum() == pytest.approx(1.0)
    mean = spec.energies_kev @ spec.fluence
    assert 40.0 < mean < 65.0
    e = np.array([30.0, 60.0, 100.0])
    bone, soft, steel = (mass_attenuation(m, e) for m in ("bone", "soft_tissue", "steel"))
    assert np.all(np.diff(bone) < 0) and np.all(bone > soft) and np.all(steel > bone)
    # NIST XCOM, water at 60 keV: 0.2059 cm^2/g
    assert mass_attenuation("water", np.array([60.0]))[0] == pytest.approx(0.2059, rel=0.02)
    assert density_from_hu(np.array([-1000.0, 0.0, 1000.0])) == pytest.approx([0.001205, 1.0, 2.0])


def test_a_bead_projects_where_the_projection_matrix_says():
    x, y, z = _grid()
    bead = np.array([7.0, -4.0, 11.0])
    sdf = np.sqrt((x - bead[0]) ** 2 + (y - bead[1]) ** 2 + (z - bead[2]) ** 2) - 1.5
    cam = _camera([0.6, 1.0, -0.25], up=(0.1, 0.0, 1.0), size=96, pixel_mm=0.8)
    li = line_integrals(_ramp(sdf) * 10.0, _affine(), cam, step_mm=0.2)
    i, j = np.unravel_index(np.argmax(li), li.shape)
    u, v = cam.project(bead[None])[0]
    assert abs(j - u) <= 1.0 and abs(i - v) <= 1.0
    # and the brightest blob's centroid is sub-pixel close
    w = np.where(li > 0.5 * li.max(), li, 0.0)
    vv, uu = np.mgrid[0 : li.shape[0], 0 : li.shape[1]]
    assert np.hypot((w * uu).sum() / w.sum() - u, (w * vv).sum() / w.sum() - v) < 0.3


def test_rotated_volume_affine_gives_the_same_image():
    """A volume stored along other axes (LPS-like flip) with the matching affine projects the same."""
    x, y, z = _grid()
    sdf = np.sqrt((x - 5.0) ** 2 + y**2 + (z + 3.0) ** 2) - 12.0
    vol = _ramp(sdf)
    cam = _camera([1.0, 0.3, 0.1])
    a = line_integrals(vol, _affine(), cam)
    flipped = vol[::-1, ::-1].copy()
    aff = _affine() @ np.array([[-1, 0, 0, N - 1], [0, -1, 0, N - 1], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    b = line_integrals(flipped, aff, cam)
    assert np.allclose(a, b, atol=1e-4)


def test_a_sub_window_camera_renders_the_same_pixels():
    """Shifting the principal point crops the image: a 37 x 29 camera (not a
    multiple of the kernel's 8 x 8 ray tiles) equals the matching window of a
    64 x 64 one, pixel for pixel."""
    x, y, z = _grid()
    vol = _ramp(np.sqrt((x - 4.0) ** 2 + (y + 2.0) ** 2 + z**2) - 20.0)
    full = _camera([0.3, 1.0, 0.2], size=64, pixel_mm=1.2)
    r0, c0, h, w = 11, 17, 37, 29
    K = full.K.copy()
    K[0, 2] -= c0
    K[1, 2] -= r0
    sub = Camera(K, full.world_to_camera, h, w)
    a = line_integrals(vol, _affine(), full)[r0 : r0 + h, c0 : c0 + w]
    b = line_integrals(vol, _affine(), sub)
    assert np.allclose(a, b, rtol=1e-5, atol=1e-6)


def test_volume_from_ct_equals_the_per_material_numpy_densities():
    """``Volume.from_ct`` (densities straight into the kernel's bricks) projects
    the same as ``material_densities`` (numpy, one array per material) within
    the uint16 quantisation, and its views agree with a float64 ``log_image``."""
    from xspine_data.sim.materials import MATERIALS
    from xspine_data.sim.projector import Volume
    from xspine_data.sim.scene import Scene, material_densities

    rng = np.random.default_rng(3)
    x, y, z = _grid(n=40)
    hu = np.where(x**2 + y**2 < 15**2, 40.0, -1000.0) + rng.normal(0, 30, x.shape)
    hu = np.where((np.abs(x) < 5) & (np.abs(y - 3) < 6), 1100.0, hu).astype(np.int16)
    mat = np.where(hu < -800, 0, np.where(hu > 350, 2, 1)).astype(np.uint8)
    aff = _affine(n=40)
    cam = _camera([1.0, 0.4, 0.1], size=32)
    a = Volume.from_ct(hu, mat, aff).line_integrals(cam, 0.5)
    b = line_integrals(material_densities(hu, mat), aff, cam, 0.5)
    assert a.shape == (3, 32, 32) and b[2].max() > 1.0
    assert np.abs(a - b).max() <= 2e-4 * b.max()
    spec = tube_spectrum(100.0, 3.0)
    mu = np.stack([mass_attenuation(m, spec.energies_kev) for m in MATERIALS])
    scene = Scene(Volume.from_ct(hu, mat, aff), {"v": cam}, spec, step_mm=0.5)
    ref = log_image(a.astype(np.float64), mu, spec)
    assert np.allclose(scene.anatomy("v"), ref, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="one grid"):
        Volume.from_ct(hu, mat[:-1], aff)
    with pytest.raises(ValueError, match="non-negative"):
        Volume.from_array(-np.ones((4, 4, 4), np.float32), aff)


def test_cropping_to_the_seen_voxels_never_changes_a_pixel():
    """``line_integrals`` projects only the voxels a view's rays reach: against the
    whole volume, identical pixels for coarse, odd-sized, oblique cameras through
    rotated anisotropic grids (where the field's edge cuts the box between rays)."""
    from xspine_data.sim.carm import rotation
    from xspine_data.sim.projector import Volume

    rng = np.random.default_rng(3)
    vol = np.ones((60, 60, 60), np.float32)
    for _ in range(12):
        aff = np.eye(4)
        aff[:3, :3] = rotation(rng.normal(size=3), rng.uniform(0, np.pi)) @ np.diag(rng.uniform(0.3, 0.8, 3))
        iso = aff[:3, :3] @ (np.array(vol.shape) - 1) / 2 + rng.normal(size=3) * 3
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        src = iso - rng.uniform(150, 500) * d
        cam = Camera(intrinsics(1020.0, rng.uniform(0.5, 6.0), 17, 20), look_at(src, iso, rng.normal(size=3)), 17, 20)
        whole = Volume.from_array(vol, aff).line_integrals(cam, 0.5)
        assert np.allclose(line_integrals(vol, aff, cam, 0.5), whole, atol=1e-5)
