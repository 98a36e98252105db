"""The cannula as an exact solid cylinder: chord length of each ray through it.

Cannula frame (docs/episodes.md): origin at the tip, +z along the shaft in the
insertion direction; the shaft runs from the tip back to z = -length.
For a ray x(t) = s + t d (unit d), the chord is the length of
{t : |x_perp(t)| <= r and -length <= x_z(t) <= 0}: the intersection of the
infinite cylinder's interval (a quadratic) with the slab between the end
caps (linear), computed per pixel in closed form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CannulaSpec:
    """outer_diameter_mm : 11G = 3.05 mm (the Stubs gauge); length_mm : 140 (the study)."""

    outer_diameter_mm: float = 3.05
    length_mm: float = 140.0


def chord_lengths(pose: np.ndarray, source: np.ndarray, directions: np.ndarray, spec: CannulaSpec) -> np.ndarray:
    """(...) mm of each ray (``source`` (3,), unit ``directions`` (..., 3)) inside the cannula at ``pose`` (4, 4)."""
    r = spec.outer_diameter_mm / 2
    rot, tip = pose[:3, :3], pose[:3, 3]
    s = rot.T @ (source - tip)  # source in the cannula frame
    d = directions @ rot  # directions in the cannula frame (R^T d as rows)
    # infinite cylinder x^2 + y^2 <= r^2
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (s[0] * d[..., 0] + s[1] * d[..., 1])
    c = s[0] ** 2 + s[1] ** 2 - r * r
    disc = b * b - 4 * a * c
    parallel = a < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(disc, 0.0))
        t0 = np.where(parallel, -np.inf, (-b - sq) / (2 * a))
        t1 = np.where(parallel, np.inf, (-b + sq) / (2 * a))
        # slab -length <= z <= 0
        za, zb = (-spec.length_mm - s[2]) / d[..., 2], (0.0 - s[2]) / d[..., 2]
    axial = np.abs(d[..., 2]) < 1e-12
    lo = np.where(axial, -np.inf, np.minimum(za, zb))
    hi = np.where(axial, np.inf, np.maximum(za, zb))
    in_slab = ~axial | ((s[2] >= -spec.length_mm) & (s[2] <= 0.0))
    in_tube = ~parallel | (c <= 0)
    t_lo, t_hi = np.maximum(np.maximum(t0, lo), 0.0), np.minimum(t1, hi)
    hit = (disc >= 0) & in_slab & in_tube
    return np.where(hit, np.maximum(t_hi - t_lo, 0.0), 0.0)


def voxelise(
    pose: np.ndarray, spec: CannulaSpec, affine: np.ndarray, shape: tuple[int, int, int], supersample: int = 3
) -> np.ndarray:
    """(X, Y, Z) float32 volume fraction of each voxel inside the cannula (supersampled), for checks."""
    r = spec.outer_diameter_mm / 2
    k = supersample
    offs = (np.arange(k) + 0.5) / k - 0.5
    out = np.zeros(shape, np.float32)
    # only voxels near the shaft: its bounding box in index space
    ends = np.array([pose[:3, 3], pose[:3, 3] - spec.length_mm * pose[:3, 2]])
    inv = np.linalg.inv(affine)
    idx_ends = ends @ inv[:3, :3].T + inv[:3, 3]
    pad = r / np.abs(np.diag(affine)[:3]).min() + 2
    lo = np.clip(np.floor(idx_ends.min(axis=0) - pad).astype(int), 0, np.array(shape))
    hi = np.clip(np.ceil(idx_ends.max(axis=0) + pad).astype(int) + 1, 0, np.array(shape))
    if np.any(hi <= lo):
        return out
    ii, jj, kk = np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij")
    acc = np.zeros(ii.shape, np.float32)
    for ox in offs:
        for oy in offs:
            for oz in offs:
                ijk = np.stack([ii + ox, jj + oy, kk + oz], axis=-1)
                p = ijk @ affine[:3, :3].T + affine[:3, 3]
                q = (p - pose[:3, 3]) @ pose[:3, :3]
                acc += (
                    (q[..., 0] ** 2 + q[..., 1] ** 2 <= r * r) & (q[..., 2] <= 0) & (q[..., 2] >= -spec.length_mm)
                ).astype(np.float32)
    out[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = acc / k**3
    return out
