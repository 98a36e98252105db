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
