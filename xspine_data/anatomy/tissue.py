"""HU of the soft tissues every part of a phantom shares, and its smooth random fields.

Values are adult means as CT texts give them (docs/phantoms.md)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

HU_AIR = -1000.0
HU_FAT = -100.0
HU_MUSCLE = 40.0
#: Unenhanced blood (the same as muscle at a clinical CT's contrast).
HU_BLOOD = 40.0


def unit_noise(shape, sigma_vox, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-spread Gaussian-smoothed noise (float32); ``sigma_vox`` per axis, in voxels."""
    g = ndimage.gaussian_filter(rng.standard_normal(shape, dtype=np.float32), sigma_vox)
    return g / max(float(g.std()), 1e-6)
