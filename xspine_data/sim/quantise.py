"""The episode store's image encoding, shared by synthesis, reading and rollout.

Images are -ln(I/I0) stored as uint16 in ``IMAGE_SCALE`` units (steps of
2.4e-4), so values clip at 65535 / 4096 = 16: near end-on steel reaches
about 33 unclipped. Every image a policy sees, stored or rendered in a
rollout, goes through ``quantise`` then ``dequantise``.
"""

from __future__ import annotations

import numpy as np

IMAGE_SCALE = 4096.0  # uint16 units per unit of -ln(I/I0)


def quantise(image: np.ndarray) -> np.ndarray:
    """(...) float -ln(I/I0) -> uint16 as stored (rounded, clipped to 0..65535)."""
    return np.clip(np.rint(image * IMAGE_SCALE), 0, 65535).astype(np.uint16)


def dequantise(stored: np.ndarray, scale: float = IMAGE_SCALE) -> np.ndarray:
    """uint16 as stored -> float32 -ln(I/I0)."""
    return np.asarray(stored, np.float32) / np.float32(scale)
