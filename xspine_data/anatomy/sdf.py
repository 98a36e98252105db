"""Signed distance functions of simple solids, used to compose phantoms.

All functions take coordinates as float arrays of any (same) shape, in mm,
and return the signed distance in mm: negative inside, positive outside.
Ellipse distances use the first-order approximation ``(F - 1) / |grad F|``
(exact on the axes, accurate to a few percent near the boundary), which is
all a voxelised phantom needs; far from the surface they only keep the sign.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9


def ellipse(x: np.ndarray, y: np.ndarray, a, b) -> np.ndarray:
    """Distance to the ellipse x^2/a^2 + y^2/b^2 = 1 (a, b may be arrays)."""
    f = np.sqrt((x / a) ** 2 + (y / b) ** 2)
    grad = np.sqrt((x / a**2) ** 2 + (y / b**2) ** 2) / np.maximum(f, _EPS)
    d = (f - 1.0) / np.maximum(grad, _EPS)
    return np.maximum(d, -np.minimum(a, b))


def box(x: np.ndarray, y: np.ndarray, z: np.ndarray, hx, hy, hz) -> np.ndarray:
    """Exact distance to an axis-aligned box of half-sizes (hx, hy, hz) at the origin."""
    qx, qy, qz = np.abs(x) - hx, np.abs(y) - hy, np.abs(z) - hz
    outside = np.sqrt(np.maximum(qx, 0) ** 2 + np.maximum(qy, 0) ** 2 + np.maximum(qz, 0) ** 2)
    inside = np.minimum(np.maximum(qx, np.maximum(qy, qz)), 0.0)
    return outside + inside


def capsule(p: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """Exact distance to the capsule of ``radius`` around segment a-b.

    p : (..., 3) float points; a, b : (3,) float segment ends.
    """
    ab = b - a
    t = np.clip(((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1) - radius


def frame_coords(p: np.ndarray, origin: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Coordinates of points ``p`` (..., 3) in the frame with ``origin`` (3,)
    and orthonormal ``axes`` (3, 3) given as columns."""
    return (p - origin) @ axes


def subgrid(axes_1d, lo: np.ndarray, hi: np.ndarray, points: bool = True):
    """Slices of the voxels inside the world box [lo, hi], and their world points (float32)."""
    sl, coords = [], []
    for i in range(3):
        ax = axes_1d[i]
        a = int(np.searchsorted(ax, lo[i]))
        b = int(np.searchsorted(ax, hi[i]))
        sl.append(slice(a, max(a, b)))
        coords.append(ax[a:b].astype(np.float32))
    if not points:
        return tuple(sl), None
    grid = np.stack(np.meshgrid(*coords, indexing="ij"), axis=-1)
    return tuple(sl), grid
