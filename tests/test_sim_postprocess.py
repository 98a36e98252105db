"""Quantum noise statistics and display mapping."""

import numpy as np
import pytest

from xspine_data.sim.postprocess import quantum_noise, to_display


def test_quantum_noise_has_poisson_statistics():
    rng = np.random.default_rng(0)
    log_img = np.full((200, 200), 1.2)  # I = exp(-1.2)
    n0 = 5000.0
    noisy = quantum_noise(log_img, n0, rng)
    counts = n0 * np.exp(-noisy.astype(np.float64))
    lam = n0 * np.exp(-1.2)
    assert counts.mean() == pytest.approx(lam, rel=0.01)
    assert counts.var() == pytest.approx(lam, rel=0.05)  # Poisson: variance = mean
    assert np.array_equal(quantum_noise(log_img, n0, np.random.default_rng(0)), noisy)  # seeded
    with pytest.raises(ValueError, match="positive photon count"):
        quantum_noise(log_img, 0.0, rng)


def test_display_window_is_monotone_and_clahe_keeps_the_shape():
    ramp = np.tile(np.linspace(0.0, 3.0, 128), (64, 1))
    img = to_display(ramp, window=(0.5, 2.5))
    assert img.dtype == np.uint8 and img[0, 0] == 0 and img[0, -1] == 255
    assert np.all(np.diff(img[0].astype(int)) >= 0)
    enhanced = to_display(ramp, window=(0.5, 2.5), clahe_clip=2.0)
    assert enhanced.shape == img.shape and enhanced.dtype == np.uint8
