"""Voxel-mask checks, independent of the meshes (for verifying plans and grades).

``cylinder_outside_mask`` samples the surface of a solid cylinder densely
and looks each sample up in a vertebra's voxel mask, so a mesh-based breach
test (python-fcl) can be cross-checked against the segmentation itself.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def cylinder_surface(
    start: np.ndarray, end: np.ndarray, radius: float, step_mm: float = 0.2, n_around: int = 48
) -> np.ndarray:
    """(M, 3) points on the mantle and both end discs of a cylinder (world mm)."""
    axis = end - start
    length = float(np.linalg.norm(axis))
    z = axis / length
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    phi = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    ring = np.cos(phi)[:, None] * x + np.sin(phi)[:, None] * y  # (A, 3)
    t = np.linspace(0.0, length, max(2, int(np.ceil(length / step_mm)) + 1))
    mantle = start + t[:, None, None] * z + radius * ring[None]
    r = np.linspace(0.0, radius, max(2, int(np.ceil(radius / step_mm)) + 1))
    discs = [c + r[:, None, None] * ring[None] for c in (start, end)]
    return np.concatenate([mantle.reshape(-1, 3)] + [d.reshape(-1, 3) for d in discs])


def cylinder_outside_mask(
    mask: np.ndarray,
    affine: np.ndarray,
    start: np.ndarray,
    end: np.ndarray,
    radius: float,
    smooth_sigma_vox: float = 0.0,
) -> float:
    """Share of the cylinder's surface samples outside ``mask`` (X, Y, Z bool; ``affine`` voxel -> world mm).

    The mask is read as a continuous indicator (trilinear, after an optional
    Gaussian blur, cut at 0.5): the surface a marching-cubes mesh of it
    approximates."""
    field = mask.astype(np.float32)
    if smooth_sigma_vox > 0:
        field = ndimage.gaussian_filter(field, smooth_sigma_vox)
    pts = cylinder_surface(start, end, radius)
    ijk = (pts - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T
    val = ndimage.map_coordinates(field, ijk.T, order=1, mode="constant", cval=0.0)
    return float(np.mean(val < 0.5))
