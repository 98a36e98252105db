"""Optional detector noise and display post-processing of DRRs.

- Quantum noise: the detector counts Poisson photons; with ``photons``
  expected per pixel in the open beam, a pixel of relative intensity I
  counts Poisson(photons * I). (An energy-integrating detector's noise is
  compound Poisson; counting statistics at the mean energy are the usual
  first-order model, as in DeepDRR's optional noise.)
- Display: a window on the log image to 8 bits, then optional CLAHE
  (OpenCV's contrast-limited adaptive histogram equalisation), the
  contrast enhancement radiograph viewers apply.
"""

from __future__ import annotations

import numpy as np


def quantum_noise(log_image: np.ndarray, photons: float, rng: np.random.Generator) -> np.ndarray:
    """The log image (-ln I/I0) with Poisson counting noise at ``photons`` per open-beam pixel."""
    if photons <= 0:
        raise ValueError(f"Expected a positive photon count per pixel. Got {photons!r} instead.")
    expected = photons * np.exp(-np.asarray(log_image, np.float64))
    counts = np.maximum(rng.poisson(expected), 0.5)  # a zero count would be an infinite log: half a photon
    return (-np.log(counts / photons)).astype(np.float32)


def to_display(
    log_image: np.ndarray, window: tuple[float, float] | None = None, clahe_clip: float = 0.0, clahe_tiles: int = 8
) -> np.ndarray:
    """(H, W) uint8: attenuation bright (as radiographs are shown), windowed to [lo, hi]
    (default: the 1st and 99.5th percentiles), then CLAHE if ``clahe_clip`` > 0."""
    import cv2

    img = np.asarray(log_image, np.float64)
    lo, hi = window if window is not None else tuple(np.percentile(img, [1.0, 99.5]))
    scaled = np.clip((img - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    out = np.rint(scaled * 255.0).astype(np.uint8)
    if clahe_clip > 0:
        out = cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(clahe_tiles, clahe_tiles)).apply(out)
    return out
