"""Resampling onto axis-aligned isotropic RAS grids.

An input image may be stored in any orientation (LPS, RAS, oblique): its
affine maps voxel indices to world RAS+ mm. Resampling onto a grid whose
axes are world x, y, z brings it to RAS without a separate reorientation
step, and two files of the same anatomy in different orientations land on
the same grid, voxel for voxel, because grid origins are snapped to
multiples of the spacing in world coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass(frozen=True)
class Grid:
    """An axis-aligned grid: voxel (i, j, k) centre = origin + spacing * (i, j, k), world RAS+ mm."""

    origin: tuple[float, float, float]
    spacing: float
    shape: tuple[int, int, int]

    @property
    def affine(self) -> np.ndarray:
        a = np.diag([self.spacing] * 3 + [1.0])
        a[:3, 3] = self.origin
        return a

    @classmethod
    def covering(cls, lo: np.ndarray, hi: np.ndarray, spacing: float) -> Grid:
        """The grid of ``spacing`` whose voxel centres cover the world box [lo, hi]."""
        origin = np.floor(np.asarray(lo) / spacing) * spacing
        shape = np.floor((np.asarray(hi) - origin) / spacing + 1e-9).astype(int) + 1
        return cls(tuple(float(v) for v in origin), float(spacing), tuple(int(n) for n in shape))


def index_box_to_world(affine: np.ndarray, lo_idx, hi_idx) -> tuple[np.ndarray, np.ndarray]:
    """World bounds of the voxel index box [lo_idx, hi_idx] (inclusive, voxel edges included)."""
    lo, hi = np.asarray(lo_idx, float) - 0.5, np.asarray(hi_idx, float) + 0.5
    corners = np.array([[a, b, c, 1.0] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
    w = corners @ affine.T
    return w[:, :3].min(axis=0), w[:, :3].max(axis=0)


def resample(
    data: np.ndarray,
    src_affine: np.ndarray,
    grid: Grid,
    out_slices: tuple[slice, slice, slice] | None = None,
    *,
    order: int = 1,
    cval: float = 0.0,
) -> np.ndarray:
    """Sample ``data`` (X, Y, Z) at the voxel centres of ``grid`` (or of a sub-box of it).

    Only the part of the source that the output touches is read, so cropping
    a large CT costs what the crop costs. Returns float32.
    """
    if out_slices is None:
        out_slices = tuple(slice(0, n) for n in grid.shape)
    start = np.array([s.start for s in out_slices], float)
    out_shape = tuple(s.stop - s.start for s in out_slices)
    m = np.linalg.inv(src_affine) @ grid.affine  # output index -> source index
    # source index box the output needs (+ the interpolation footprint)
    corners = np.array(
        [[a, b, c, 1.0] for a in (0, out_shape[0] - 1) for b in (0, out_shape[1] - 1) for c in (0, out_shape[2] - 1)]
    )
    src = (corners + np.r_[start, 0]) @ m.T
    lo = np.maximum(np.floor(src[:, :3].min(axis=0)).astype(int) - 2, 0)
    hi = np.minimum(np.ceil(src[:, :3].max(axis=0)).astype(int) + 3, np.array(data.shape))
    if np.any(hi <= lo):
        return np.full(out_shape, cval, np.float32)
    sub = np.asarray(data[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], dtype=np.float32)
    mat = m[:3, :3]
    offset = mat @ start + m[:3, 3] - lo
    if np.allclose(mat, np.diag(np.diag(mat)), atol=1e-12):
        mat = np.diag(mat)  # scipy's fast path for axis-aligned grids
    return ndimage.affine_transform(
        sub, mat, offset=offset, output_shape=out_shape, order=order, mode="constant", cval=cval
    )
