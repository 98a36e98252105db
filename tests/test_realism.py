"""The realism benchmark's image statistics against analytic cases (benchmarks/bench_realism.py)."""

import importlib.util

import numpy as np
import pytest
from helpers import REPO


def _bench():
    spec = importlib.util.spec_from_file_location("bench_realism", REPO / "benchmarks" / "bench_realism.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_spectral_slope_of_white_noise_and_of_a_power_law_field():
    b = _bench()
    rng = np.random.default_rng(0)
    freq, power = b.radial_spectrum(rng.normal(size=(128, 128)), pixel_mm=0.5)
    assert abs(b.slope(freq, power)) < 0.3  # white: flat
    # a field with power ~ |k|^-3 (amplitude |k|^-1.5), made in Fourier space
    k = np.hypot(*np.meshgrid(np.fft.fftfreq(256), np.fft.fftfreq(256), indexing="ij"))
    amp = np.where(k > 0, k, np.inf) ** -1.5
    field = np.real(np.fft.ifft2(amp * np.exp(2j * np.pi * rng.uniform(size=k.shape))))
    freq, power = b.radial_spectrum(field, pixel_mm=0.5)
    assert b.slope(freq, power) == pytest.approx(-3.0, abs=0.35)
    assert freq.max() == pytest.approx(1.0, abs=0.02)  # Nyquist: 1 / (2 x 0.5 mm)


def test_contrast_and_air_share_on_a_hand_built_view():
    from xspine_data.sim.carm import CarmParams, view_camera

    b = _bench()
    cam = view_camera(np.array([0.0, 1.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]), CarmParams(image_px=64))
    cube = np.array([[x, 0.0, z] for x in (-10.0, 10.0) for z in (-10.0, 10.0)])  # its projection: a square
    inside = b.hull_mask(cam, cube)
    p = np.where(inside, 3.0, 1.0)
    p[:, :8] = 0.0  # a band of air at the left edge
    s = b.view_stats(p, cam, cube, CarmParams().sid_mm)
    assert s["contrast"] == pytest.approx(2.0)
    assert s["air_pct"] == pytest.approx(100.0 * 8 / 64)
    assert s["extent_w_mm"] == pytest.approx(20.0) and s["extent_h_mm"] == pytest.approx(20.0)  # at the isocentre
    side_px = 20.0 / (CarmParams().sid_mm / cam.K[0, 0])
    assert side_px**2 <= inside.sum() <= (side_px + 2) ** 2  # the square, its edge pixels included


def test_isthmus_wall_and_core_on_a_hand_built_tube():
    """A tube of 600 HU wall (2 mm) round a 250 HU core, oblique to the grid: the wall's peak and
    the core's median come back within the linear interpolation's blur."""
    import pandas as pd

    b = _bench()
    n = 64
    axis = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).astype(float)
    rel = idx * 0.5 - 16.0  # 0.5 mm voxels, the centre at the origin
    radial = np.linalg.norm(rel - (rel @ axis)[..., None] * axis, axis=-1)
    ct = np.where(radial < 3.0, 250.0, np.where(radial < 5.0, 600.0, -100.0)).astype(np.float32)
    affine = np.diag([0.5, 0.5, 0.5, 1.0])
    affine[:3, 3] = -16.0

    class Group(dict):
        attrs = {"affine": affine.tolist()}

    class FakeStore:
        def open_object(self, stage, key):
            return Group(ct=ct)

    rows = pd.DataFrame([{"subject": "s", "level": "T7", "side": "left", "import_key": "k",
                          "isthmus_centre_mm": np.zeros(3), "direction": axis, "isthmus_width_mm": 8.0,
                          "isthmus_height_mm": 8.0}])  # fmt: skip
    out = b.isthmus_hu(FakeStore(), rows).iloc[0]
    assert out["wall_hu"] == pytest.approx(600.0, abs=5.0)
    assert out["core_hu"] == pytest.approx(250.0, abs=5.0)
