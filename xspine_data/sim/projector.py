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
(``raycast.integrate``, a numba kernel; ``Volume`` holds a volume laid out for
it). Channels are typically per-material densities, so
the result is per-material density line integrals (g/cm^2 when densities
are g/cm^3: the step is converted to cm).
"""

from __future__ import annotations

import itertools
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
        # d = R^T K^-1 (u, v, 1), written as broadcasts: a BLAS matmul here would
        # leave OpenBLAS threads spinning, which slows the next numba kernel by 40 %
        m = self.world_to_camera[:3, :3].T @ np.linalg.inv(self.K)  # (3, 3) pixel -> world direction
        u = np.arange(self.width, dtype=np.float64)
        v = np.arange(self.height, dtype=np.float64)[:, None]
        world = np.empty((self.height, self.width, 3))
        for a in range(3):
            world[..., a] = m[a, 0] * u + m[a, 1] * v + m[a, 2]
        return world / np.sqrt((world * world).sum(axis=-1, keepdims=True))


def look_at(source: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(4, 4) world -> camera extrinsics for a source looking at ``target``: image rows
    run along -up (``up`` at the top), columns along z x up (right-handed: the image is
    the scene as seen from the source)."""
    z = target - source
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)  # image u axis (columns)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)  # image v axis (rows), -up
    r = np.stack([x, y, z])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = r, -r @ source
    return m


def intrinsics(
    sdd_mm: float, pixel_mm: float, height: int, width: int, cu: float | None = None, cv: float | None = None
) -> np.ndarray:
    """Pinhole K of a flat detector ``sdd_mm`` from the source with square pixels of ``pixel_mm``."""
    f = sdd_mm / pixel_mm
    cu = (width - 1) / 2 if cu is None else cu
    cv = (height - 1) / 2 if cv is None else cv
    return np.array([[f, 0.0, cu], [0.0, f, cv], [0.0, 0.0, 1.0]])


def _seen_box(shape, affine: np.ndarray, camera: Camera, margin: int = 2):
    """Index box [lo, hi) of the voxels the camera's rays cross.

    The region is the view's frustum cut by the volume's box; its extremes lie
    on the border rays (entry and exit points, all border pixels) or at box
    corners inside the frustum. The margin adds the spacing of neighbouring
    border rays at their farthest point, so nothing between two of them is lost."""
    h, w = camera.height, camera.width
    dirs_all = camera.ray_directions()
    border = np.concatenate([dirs_all[0], dirs_all[-1], dirs_all[:, 0], dirs_all[:, -1]])
    inv = np.linalg.inv(affine)
    src = inv[:3, :3] @ camera.source + inv[:3, 3]
    d = border @ inv[:3, :3].T  # index units per mm
    box_lo, box_hi = np.full(3, -0.5), np.asarray(shape, float) - 0.5
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (box_lo - src) / d, (box_hi - src) / d
    t0 = np.maximum(np.nanmax(np.minimum(a, b), axis=1), 0.0)
    t1 = np.nanmin(np.maximum(a, b), axis=1)
    hit = t1 > t0
    pts = [src + t0[hit, None] * d[hit], src + t1[hit, None] * d[hit]]
    corners = np.array(list(itertools.product(*zip(box_lo, box_hi))))  # the box's 8 corners, index space
    world = corners @ affine[:3, :3].T + affine[:3, 3]
    cam = world @ camera.world_to_camera[:3, :3].T + camera.world_to_camera[:3, 3]
    front = cam[:, 2] > 0
    uv = camera.project(world)
    inside = front & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
    pts.append(corners[inside])
    if np.all(src >= box_lo) and np.all(src <= box_hi):
        pts.append(src[None])
    pts = np.concatenate(pts)
    if not len(pts):  # no ray reaches the box
        return None, None
    reach = float(np.nanmax(np.where(hit, t1, 0.0))) if hit.any() else 0.0
    spacing = reach / abs(camera.K[0, 0]) * float(np.abs(inv[:3, :3]).sum(axis=1).max())  # border ray gap, voxels
    pad = margin + int(np.ceil(spacing))
    lo = np.clip(np.floor(pts.min(axis=0)).astype(int) - pad, 0, shape)
    hi = np.clip(np.ceil(pts.max(axis=0)).astype(int) + pad + 1, 0, shape)
    return lo, hi


class Volume:
    """Up to three channels of a voxel volume, laid out once for the ray kernel
    (uint16 bricks, see ``raycast``), with its voxel -> world affine; shared by
    every view.

    ``Volume.from_ct`` fills the per-material densities straight from HU and
    material codes: 0.47 GB for the 265 x 317 x 666 example at 0.5 mm, and
    no intermediate copy. ``scale`` is the quantisation (uint16 units per
    unit value, a power of two)."""

    def __init__(self, bricks: np.ndarray, shape, affine: np.ndarray, channels: int, scale: float, origin=None):
        self.bricks = bricks
        self.shape = tuple(int(n) for n in shape)
        self.affine = np.asarray(affine, np.float64)
        self.channels = channels
        self.scale = float(scale)
        self.origin = (
            np.zeros(3) if origin is None else np.asarray(origin, float)
        )  # index of voxel 0 in the affine's grid
        self._inv = np.linalg.inv(self.affine)

    @classmethod
    def from_array(cls, volume: np.ndarray, affine: np.ndarray, box: tuple | None = None) -> Volume:
        """(C <= 3, X, Y, Z) non-negative channels (or (X, Y, Z)); ``box`` (lo, hi) keeps only that index range.

        The scale is the largest power of two that keeps the maximum within uint16."""
        from .raycast import CHANNELS, brick_grid, fill_from_channels

        vol4 = volume[None] if volume.ndim == 3 else volume
        if vol4.shape[0] > CHANNELS:
            raise ValueError(f"Expected at most {CHANNELS} channels. Got {vol4.shape[0]} instead.")
        lo = np.zeros(3, int) if box is None else np.clip(np.asarray(box[0], int), 0, vol4.shape[1:])
        hi = np.asarray(vol4.shape[1:]) if box is None else np.clip(np.asarray(box[1], int), lo, vol4.shape[1:])
        sub = np.ascontiguousarray(vol4[:, lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], np.float32)
        top = float(sub.max()) if sub.size else 0.0
        if sub.size and (float(sub.min()) < 0 or not np.isfinite(top)):
            raise ValueError("Expected finite, non-negative voxel values.")
        scale = 2.0 ** np.floor(np.log2(65535.0 / top)) if top > 0 else 1.0
        bricks = np.empty(brick_grid(sub.shape[1:]) + (9, 9, 9, CHANNELS), np.uint16)
        fill_from_channels(bricks, sub, np.float32(scale))
        return cls(bricks, sub.shape[1:], affine, vol4.shape[0], scale, lo)

    @classmethod
    def from_ct(cls, hu: np.ndarray, materials: np.ndarray, affine: np.ndarray) -> Volume:
        """Per-material densities (g/cm^3, ``MATERIALS`` order) from HU and material codes.

        Densities above 4 g/cm^3 (HU > 3000: metal, extended-range scans) are
        clipped to 4 by the uint16 layout."""
        from .physics import AIR_DENSITY
        from .raycast import CHANNELS, DENSITY_SCALE, brick_grid, fill_from_ct

        if hu.shape != materials.shape:
            raise ValueError(f"Expected HU and materials on one grid. Got {hu.shape} and {materials.shape} instead.")
        if materials.size and (int(materials.max()) >= CHANNELS or int(materials.min()) < 0):
            raise ValueError(
                f"Expected material codes 0-{CHANNELS - 1}. Got {int(materials.min())}-{int(materials.max())} instead."
            )
        bricks = np.empty(brick_grid(hu.shape) + (9, 9, 9, CHANNELS), np.uint16)
        fill_from_ct(
            bricks,
            np.ascontiguousarray(hu),
            np.ascontiguousarray(materials, np.uint8),
            np.float32(AIR_DENSITY),
            np.float32(DENSITY_SCALE),
        )
        return cls(bricks, hu.shape, affine, CHANNELS, DENSITY_SCALE)

    @property
    def nbytes(self) -> int:
        return self.bricks.nbytes

    def line_integrals(self, camera: Camera, step_mm: float = 0.5) -> np.ndarray:
        """(C, H, W) float32 integrals, value x cm, along each pixel's ray (see ``line_integrals``)."""
        from .raycast import integrate, tile_order

        src = self._inv[:3, :3] @ camera.source + self._inv[:3, 3] - self.origin
        order = tile_order(camera.height, camera.width)
        world = camera.ray_directions().reshape(-1, 3)[order]
        m = self._inv[:3, :3]
        dirs = np.empty_like(world)  # index units per mm; broadcasts, not BLAS (see Camera.ray_directions)
        for a in range(3):
            dirs[:, a] = world[:, 0] * m[a, 0] + world[:, 1] * m[a, 1] + world[:, 2] * m[a, 2]
        flat = np.empty((3, camera.height * camera.width), np.float32)
        shape = np.array(self.shape, np.int64)
        flat[:, order] = integrate(self.bricks, shape, src.astype(np.float64), dirs, float(step_mm), self.scale)
        return (flat[: self.channels] / np.float32(10.0)).reshape(self.channels, camera.height, camera.width)


def line_integrals(volume: np.ndarray, affine: np.ndarray, camera: Camera, step_mm: float = 0.5) -> np.ndarray:
    """(C, H, W) integrals along each pixel's ray of a (C, X, Y, Z) volume (or (X, Y, Z) -> (H, W)).

    ``affine`` maps voxel index to world mm (any rotation, as in a subject
    store). The value at a point is the trilinear interpolation of the voxel
    values (falling to zero one voxel outside the volume); samples sit at
    the midpoints of ``step_mm`` along each ray from the source; integrals
    are in value x cm. Channels go three at a time through the kernel, over
    only the voxels this view's rays reach; to project one volume in many
    views, build a ``Volume`` once instead."""
    single = volume.ndim == 3
    vol4 = volume[None] if single else volume
    c = vol4.shape[0]
    lo, hi = _seen_box(vol4.shape[1:], affine, camera)
    if lo is None:
        out = np.zeros((c, camera.height, camera.width), np.float32)
    else:
        out = np.concatenate(
            [
                Volume.from_array(vol4[k : k + 3], affine, (lo, hi)).line_integrals(camera, step_mm)
                for k in range(0, c, 3)
            ]
        )
    return out[0] if single else out
