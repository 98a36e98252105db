"""Cone-beam projection of voxel volumes: pinhole cameras and ray line integrals.

Camera (DiffDRR / OpenCV pinhole convention): ``K`` (3, 3) intrinsics in
pixels, ``world_to_camera`` (4, 4) extrinsics (world RAS+ mm -> camera mm;
camera +z points from the source towards the detector), ``P = K [R | t]``
(3, 4). A world point X projects to pixel (u, v) = (P X)[:2] / (P X)[2],
u along image columns, v along rows; pixel (i, j) is centred at u = j,
v = i. The X-ray source sits at the camera centre.

Line integrals: for every pixel, the integral of each channel of a volume
along the ray from the source through that pixel, by trilinear sampling
(torch ``grid_sample``) at a fixed step in mm, over the stretch of the ray
inside the volume's box. Channels are typically per-material densities, so
the result is per-material density line integrals (g/cm^2 when densities
are g/cm^3: the step is converted to cm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class Camera:
    """K : (3, 3) pixels; world_to_camera : (4, 4) rigid; height, width : pixels."""

    K: np.ndarray
    world_to_camera: np.ndarray
    height: int
    width: int

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix, world mm -> homogeneous pixels."""
        return self.K @ self.world_to_camera[:3]

    @property
    def source(self) -> np.ndarray:
        """(3,) source position, world mm."""
        r, t = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return -r.T @ t

    def project(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) world mm -> (n, 2) pixels (u, v)."""
        h = np.c_[points, np.ones(len(points))] @ self.P.T
        return h[:, :2] / h[:, 2:3]

    def ray_directions(self) -> np.ndarray:
        """(H, W, 3) unit world directions from the source through each pixel centre."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        pix = np.stack([u, v, np.ones_like(u)], axis=-1)
        cam = pix @ np.linalg.inv(self.K).T
        world = cam @ self.world_to_camera[:3, :3]  # R^T applied to row vectors
        return world / np.linalg.norm(world, axis=-1, keepdims=True)


def look_at(source: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(4, 4) world -> camera extrinsics for a source looking at ``target``; image rows run along -up."""
    z = target - source
    z = z / np.linalg.norm(z)
    x = np.cross(z, -up)  # image u axis (columns)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image v axis (rows), ~ -up
    r = np.stack([x, y, z])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, -r @ source
    return m


def intrinsics(sdd_mm: float, pixel_mm: float, height: int, width: int, cu: float | None = None, cv: float | None = None) -> np.ndarray:
    """Pinhole K of a flat detector ``sdd_mm`` from the source with square pixels of ``pixel_mm``."""
    f = sdd_mm / pixel_mm
    cu = (width - 1) / 2 if cu is None else cu
    cv = (height - 1) / 2 if cv is None else cv
    return np.array([[f, 0.0, cu], [0.0, f, cv], [0.0, 0.0, 1.0]])


def _box_range(source: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[float, float]:
    """Smallest t-range [t0, t1] (mm) that covers every ray's stretch inside the box (slab method)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (lo - source) / dirs
        b = (hi - source) / dirs
    t_near = np.nanmax(np.minimum(a, b), axis=-1)
    t_far = np.nanmin(np.maximum(a, b), axis=-1)
    hit = t_far > np.maximum(t_near, 0)
    if not hit.any():
        return 0.0, 0.0
    return float(max(t_near[hit].min(), 0.0)), float(t_far[hit].max())


def line_integrals(volume: np.ndarray, affine: np.ndarray, camera: Camera, step_mm: float = 0.5, rows_per_chunk: int = 32) -> np.ndarray:
    """(C, H, W) integrals along each pixel's ray of a (C, X, Y, Z) volume (or (X, Y, Z) -> (H, W)).

    ``affine`` maps voxel index to world mm (any rotation, as in a subject
    store). The value at a point is the trilinear interpolation of the voxel
    values (zero outside the volume); integrals are in value x cm."""
    single = volume.ndim == 3
    vol = torch.from_numpy(np.ascontiguousarray(volume[None] if single else volume, dtype=np.float32))[None]  # (1, C, X, Y, Z)
    shape = np.array(vol.shape[2:], dtype=np.float64)
    inv = np.linalg.inv(affine)
    corners = np.array([[i, j, k] for i in (-0.5, shape[0] - 0.5) for j in (-0.5, shape[1] - 0.5) for k in (-0.5, shape[2] - 0.5)])
    world_corners = corners @ affine[:3, :3].T + affine[:3, 3]
    dirs = camera.ray_directions()
    src = camera.source
    t0, t1 = _box_range(src, dirs, world_corners.min(axis=0), world_corners.max(axis=0))
    c = vol.shape[1]
    out = np.zeros((c, camera.height, camera.width), np.float32)
    if t1 <= t0:
        return out[0] if single else out
    ts = np.arange(t0 + step_mm / 2, t1, step_mm)  # midpoint rule
    # world -> normalised grid coordinates of grid_sample (align_corners=True: -1 and 1 are the end voxel centres)
    to_idx = inv[:3, :3]
    scale = 2.0 / np.maximum(shape - 1, 1)
    for r0 in range(0, camera.height, rows_per_chunk):
        d = dirs[r0 : r0 + rows_per_chunk]  # (h, W, 3)
        idx0 = (src - affine[:3, 3]) @ to_idx.T  # source in index space
        didx = d @ to_idx.T  # (h, W, 3) index units per mm
        pts = idx0 + ts[None, None, :, None] * didx[:, :, None, :]  # (h, W, S, 3) voxel indices
        g = pts * scale - 1.0
        grid = torch.from_numpy(g[..., ::-1].astype(np.float32).copy())[None]  # (1, h, W, S, 3): (z, y, x) order
        with torch.no_grad():
            s = torch.nn.functional.grid_sample(vol, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        out[:, r0 : r0 + len(d)] = s[0].sum(dim=-1).numpy() * (step_mm / 10.0)
    return out[0] if single else out
