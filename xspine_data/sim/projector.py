"""Cone-beam projection of voxel volumes: pinhole cameras and ray line integrals.

Camera (DiffDRR / OpenCV pinhole convention): ``K`` (3, 3) intrinsics in
pixels, ``world_to_camera`` (4, 4) extrinsics (world RAS+ mm -> camera mm;
camera +z points from the source towards the detector), ``P = K [R | t]``
(3, 4). A world point X projects to pixel (u, v) = (P X)[:2] / (P X)[2],
u along image columns, v along rows; pixel (i, j) is centred at u = j,
v = i. The X-ray source sits at the camera centre.

Line integrals: for every pixel, the integral of each channel of a volume
along the ray from the source through that pixel, by trilinear sampling at
a fixed step in mm over the stretch of the ray inside the volume's box
(``raycast.integrate``, a numba kernel). Channels are typically per-material densities, so
the result is per-material density line integrals (g/cm^2 when densities
are g/cm^3: the step is converted to cm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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


def _seen_box(shape, affine: np.ndarray, camera: Camera, every: int = 8, margin: int = 3):
    """Index box [lo, hi) of the voxels the camera's rays cross, from a grid of rays
    (every ``every``-th pixel and the image border), padded by ``margin`` voxels."""
    h, w = camera.height, camera.width
    rows = np.unique(np.r_[np.arange(0, h, every), h - 1])
    cols = np.unique(np.r_[np.arange(0, w, every), w - 1])
    dirs = camera.ray_directions()[np.ix_(rows, cols)].reshape(-1, 3)
    inv = np.linalg.inv(affine)
    src = inv[:3, :3] @ camera.source + inv[:3, 3]
    d = dirs @ inv[:3, :3].T  # index space
    box_lo, box_hi = np.full(3, -0.5), np.asarray(shape, float) - 0.5
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (box_lo - src) / d, (box_hi - src) / d
    t0 = np.maximum(np.nanmax(np.minimum(a, b), axis=1), 0.0)
    t1 = np.nanmin(np.maximum(a, b), axis=1)
    hit = t1 > t0
    if not hit.any():
        return None, None
    pts = np.concatenate([src + t0[hit, None] * d[hit], src + t1[hit, None] * d[hit]])
    lo = np.clip(np.floor(pts.min(axis=0)).astype(int) - margin, 0, shape)
    hi = np.clip(np.ceil(pts.max(axis=0)).astype(int) + margin + 1, 0, shape)
    return lo, hi


def line_integrals(volume: np.ndarray, affine: np.ndarray, camera: Camera, step_mm: float = 0.5) -> np.ndarray:
    """(C, H, W) integrals along each pixel's ray of a (C, X, Y, Z) volume (or (X, Y, Z) -> (H, W)).

    ``affine`` maps voxel index to world mm (any rotation, as in a subject
    store). The value at a point is the trilinear interpolation of the voxel
    values (falling to zero one voxel outside the volume); samples sit at
    the midpoints of ``step_mm`` along each ray from the source; integrals
    are in value x cm."""
    from .raycast import integrate, prepare

    single = volume.ndim == 3
    vol4 = volume[None] if single else volume
    c = vol4.shape[0]
    lo, hi = _seen_box(vol4.shape[1:], affine, camera)
    if lo is None:
        out = np.zeros((c, camera.height, camera.width), np.float32)
        return out[0] if single else out
    sub = prepare(vol4[:, lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]])  # the voxels rays reach
    inv = np.linalg.inv(affine)
    src = inv[:3, :3] @ camera.source + inv[:3, 3] - lo  # source in the sub-volume's index space
    dirs = (camera.ray_directions().reshape(-1, 3) @ inv[:3, :3].T).astype(np.float64)  # index units per mm
    out = integrate(sub, src.astype(np.float64), dirs, float(step_mm)).astype(np.float32) / 10.0
    out = out.reshape(c, camera.height, camera.width)
    return out[0] if single else out
