"""Trilinear ray integration kernels (numba, parallel over tiles of rays).

Written by hand because no maintained CPU library integrates several
channels along arbitrary cone-beam rays with trilinear sampling at a fixed
step: torch's ``grid_sample`` does the sampling but needs every sample point
materialised (8.1 s for the benchmark's four views against 0.3 s here),
while these kernels walk each ray over its own stretch inside the volume
with nothing stored.

Conventions match ``grid_sample(..., padding_mode="zeros",
align_corners=True)``: voxel values sit at integer indices, the field is
trilinear between them and falls linearly to zero one voxel outside.

Layout (measured on the benchmark's real CT, 2 cores; each step kept
because it paid):

- A zero border of one voxel (no bounds checks in the loop).
- Three channels, one per material (``materials.MATERIALS``), last and
  unrolled by hand: a loop over a run-time channel count is 2.3x slower.
- Values quantised to uint16 with a power-of-two scale (``scale`` units per
  unit value; 16384 per g/cm^3 for densities, so steps of 6e-5 g/cm^3 up to
  4 g/cm^3): half the memory traffic of float32, and dequantising is exact.
- Bricks of 8 x 8 x 8 voxels stored with a one-voxel apron (9^3, 1.42x the
  voxels), so a sample's eight corners are one contiguous 4 KB block and a
  ray stays in a brick for several steps (uint16 bricks: 0.34 s for the four
  views against 0.45 s flat uint16 and 0.55 s flat float32).
- Rays in 8 x 8 pixel tiles so that neighbouring rays reuse cached bricks (1.3x).
- ``fastmath`` allows only reassociation and contraction (2.4x: the corner
  products are summed as vectors). Results are identical run to run; across
  CPUs with other vector widths they may differ in the last bits.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

CHANNELS = 3
TILE = 8


BRICK = 8
DENSITY_SCALE = 16384.0  # uint16 units per g/cm^3 (2^14: exact to undo; up to 4 g/cm^3)


def brick_grid(shape) -> tuple[int, int, int]:
    """Bricks per axis for an (X, Y, Z) volume: padded corners run to index N + 1."""
    return tuple((n + 1 + BRICK - 1) // BRICK for n in shape)


@njit(parallel=True, cache=True)
def fill_from_channels(bricks, volume, scale):
    """bricks (BX, BY, BZ, 9, 9, 9, 3) uint16 <- volume (C <= 3, X, Y, Z) float32 x scale, rounded."""
    c_n, nx, ny, nz = volume.shape
    bx, by, bz = bricks.shape[0], bricks.shape[1], bricks.shape[2]
    for b in prange(bx * by * bz):
        bi = b // (by * bz)
        bj = (b // bz) % by
        bk = b % bz
        for a in range(BRICK + 1):
            i = bi * BRICK + a - 1  # unpadded index
            for e in range(BRICK + 1):
                j = bj * BRICK + e - 1
                for f in range(BRICK + 1):
                    k = bk * BRICK + f - 1
                    inside = 0 <= i < nx and 0 <= j < ny and 0 <= k < nz
                    for c in range(CHANNELS):
                        v = 0.0
                        if inside and c < c_n:
                            v = volume[c, i, j, k] * scale + 0.5
                            v = min(max(v, 0.0), 65535.0)
                        bricks[bi, bj, bk, a, e, f, c] = np.uint16(v)


@njit(parallel=True, cache=True)
def fill_from_ct(bricks, hu, materials, air_density, scale):
    """bricks <- per-material densities straight from HU and material codes (no
    float copy of the CT): rho = max(1 + HU / 1000, air) (``physics.density_from_hu``)
    in the voxel's material channel, zero in the others."""
    nx, ny, nz = hu.shape
    bx, by, bz = bricks.shape[0], bricks.shape[1], bricks.shape[2]
    for b in prange(bx * by * bz):
        bi = b // (by * bz)
        bj = (b // bz) % by
        bk = b % bz
        for a in range(BRICK + 1):
            i = bi * BRICK + a - 1
            for e in range(BRICK + 1):
                j = bj * BRICK + e - 1
                for f in range(BRICK + 1):
                    k = bk * BRICK + f - 1
                    m = -1
                    v = 0.0
                    if 0 <= i < nx and 0 <= j < ny and 0 <= k < nz:
                        rho = np.float32(1.0) + np.float32(hu[i, j, k]) / np.float32(
                            1000.0
                        )  # as density_from_hu, in float32
                        if rho < air_density:
                            rho = air_density
                        m = materials[i, j, k]
                        v = min(rho * scale + 0.5, 65535.0)
                    for c in range(CHANNELS):
                        bricks[bi, bj, bk, a, e, f, c] = np.uint16(v) if c == m else np.uint16(0)


def tile_order(height: int, width: int, tile: int = TILE) -> np.ndarray:
    """Flat pixel indices ordered tile by tile (rows of ``tile`` x ``tile`` blocks)."""
    i, j = np.divmod(np.arange(height * width), width)
    return np.lexsort((j, i, j // tile, i // tile))


@njit(parallel=True, cache=True, fastmath={"reassoc", "contract"})
def integrate(bricks, shape, src, dirs, step, scale):
    """bricks from ``fill_*`` of an (X, Y, Z) = ``shape`` volume; src (3,) index
    coordinates of the source; dirs (P, 3) index units per mm, in tile order
    -> (3, P) float32: sums of the field at midpoints of ``step`` mm, times
    ``step``, in the volume's units (quantised units / ``scale``)."""
    n_p = dirs.shape[0]
    out = np.zeros((CHANNELS, n_p), np.float32)
    s = src + 1.0  # padded coordinates: the field's support [-1, N] becomes [0, N + 1]
    hi = np.array([shape[0] + 1.0, shape[1] + 1.0, shape[2] + 1.0])
    imax = np.array([shape[0], shape[1], shape[2]])
    mask = BRICK - 1
    unit = step / scale
    chunk = TILE * TILE
    for b in prange((n_p + chunk - 1) // chunk):
        for p in range(b * chunk, min((b + 1) * chunk, n_p)):
            t0, t1 = 0.0, 1e30
            for a in range(3):
                d = dirs[p, a]
                if abs(d) < 1e-12:
                    if s[a] <= 0.0 or s[a] >= hi[a]:
                        t1 = -1.0
                else:
                    ta, tb = (0.0 - s[a]) / d, (hi[a] - s[a]) / d
                    if ta > tb:
                        ta, tb = tb, ta
                    t0 = max(t0, ta)
                    t1 = min(t1, tb)
            if t1 <= t0:
                continue
            # samples on the global grid t = (m + 0.5) step, so neighbouring rays and volumes agree
            m0 = int(np.floor(t0 / step - 0.5)) + 1
            m1 = int(np.floor(t1 / step - 0.5))
            a0, a1, a2 = 0.0, 0.0, 0.0
            for m in range(m0, m1 + 1):
                t = (m + 0.5) * step
                x = s[0] + t * dirs[p, 0]
                y = s[1] + t * dirs[p, 1]
                z = s[2] + t * dirs[p, 2]
                # inside [0, N + 1] so truncation is floor; the clamp guards the far face
                i = min(max(int(x), 0), imax[0])
                j = min(max(int(y), 0), imax[1])
                k = min(max(int(z), 0), imax[2])
                fx, fy, fz = x - i, y - j, z - k
                gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
                vol = bricks[i >> 3, j >> 3, k >> 3]  # the 9^3 brick holding all eight corners (BRICK = 8)
                i, j, k = i & mask, j & mask, k & mask
                w000, w100, w010, w110 = gx * gy * gz, fx * gy * gz, gx * fy * gz, fx * fy * gz
                w001, w101, w011, w111 = gx * gy * fz, fx * gy * fz, gx * fy * fz, fx * fy * fz
                a0 += (
                    w000 * vol[i, j, k, 0]
                    + w100 * vol[i + 1, j, k, 0]
                    + w010 * vol[i, j + 1, k, 0]
                    + w110 * vol[i + 1, j + 1, k, 0]
                    + w001 * vol[i, j, k + 1, 0]
                    + w101 * vol[i + 1, j, k + 1, 0]
                    + w011 * vol[i, j + 1, k + 1, 0]
                    + w111 * vol[i + 1, j + 1, k + 1, 0]
                )
                a1 += (
                    w000 * vol[i, j, k, 1]
                    + w100 * vol[i + 1, j, k, 1]
                    + w010 * vol[i, j + 1, k, 1]
                    + w110 * vol[i + 1, j + 1, k, 1]
                    + w001 * vol[i, j, k + 1, 1]
                    + w101 * vol[i + 1, j, k + 1, 1]
                    + w011 * vol[i, j + 1, k + 1, 1]
                    + w111 * vol[i + 1, j + 1, k + 1, 1]
                )
                a2 += (
                    w000 * vol[i, j, k, 2]
                    + w100 * vol[i + 1, j, k, 2]
                    + w010 * vol[i, j + 1, k, 2]
                    + w110 * vol[i + 1, j + 1, k, 2]
                    + w001 * vol[i, j, k + 1, 2]
                    + w101 * vol[i + 1, j, k + 1, 2]
                    + w011 * vol[i, j + 1, k + 1, 2]
                    + w111 * vol[i + 1, j + 1, k + 1, 2]
                )
            out[0, p] = a0 * unit
            out[1, p] = a1 * unit
            out[2, p] = a2 * unit
    return out
