"""Trilinear ray integration kernel (numba, parallel over rays).

Written by hand because no maintained CPU library integrates many channels
along arbitrary cone-beam rays with trilinear sampling at a fixed step:
torch's ``grid_sample`` does the sampling but needs every sample point
materialised (~10 M samples/s here), while this kernel walks each ray over
its own stretch inside the volume with nothing stored.

Conventions match ``grid_sample(..., padding_mode="zeros",
align_corners=True)``: voxel values sit at integer indices, the field is
trilinear between them and falls linearly to zero one voxel outside.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


def prepare(volume: np.ndarray) -> np.ndarray:
    """(C, X, Y, Z) -> (X + 2, Y + 2, Z + 2, C) float32: channels last (one cache line
    per corner) and a zero border, so the kernel needs no bounds checks."""
    padded = np.pad(np.asarray(volume, np.float32), ((0, 0), (1, 1), (1, 1), (1, 1)))
    return np.ascontiguousarray(np.moveaxis(padded, 0, -1))


@njit(parallel=True, cache=True, fastmath=False)
def integrate(vol, src, dirs, step):
    """vol from ``prepare`` (X+2, Y+2, Z+2, C); src (3,) index coordinates of the
    source in the *unpadded* volume; dirs (P, 3) index units per mm -> (C, P)
    float64: sums of the field at midpoints of ``step`` mm, times ``step``."""
    n_c = vol.shape[3]
    n_p = dirs.shape[0]
    out = np.zeros((n_c, n_p))
    s = src + 1.0  # padded coordinates: the field's support [-1, N] becomes [0, N + 1]
    hi = np.array([vol.shape[0] - 1.0, vol.shape[1] - 1.0, vol.shape[2] - 1.0])
    imax = np.array([vol.shape[0] - 2, vol.shape[1] - 2, vol.shape[2] - 2])
    for p in prange(n_p):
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
        acc = np.zeros(n_c)
        for m in range(m0, m1 + 1):
            t = (m + 0.5) * step
            x = s[0] + t * dirs[p, 0]
            y = s[1] + t * dirs[p, 1]
            z = s[2] + t * dirs[p, 2]
            i = min(max(int(np.floor(x)), 0), imax[0])
            j = min(max(int(np.floor(y)), 0), imax[1])
            k = min(max(int(np.floor(z)), 0), imax[2])
            fx, fy, fz = x - i, y - j, z - k
            w000 = (1 - fx) * (1 - fy) * (1 - fz)
            w100 = fx * (1 - fy) * (1 - fz)
            w010 = (1 - fx) * fy * (1 - fz)
            w110 = fx * fy * (1 - fz)
            w001 = (1 - fx) * (1 - fy) * fz
            w101 = fx * (1 - fy) * fz
            w011 = (1 - fx) * fy * fz
            w111 = fx * fy * fz
            for c in range(n_c):
                acc[c] += (
                    w000 * vol[i, j, k, c]
                    + w100 * vol[i + 1, j, k, c]
                    + w010 * vol[i, j + 1, k, c]
                    + w110 * vol[i + 1, j + 1, k, c]
                    + w001 * vol[i, j, k + 1, c]
                    + w101 * vol[i + 1, j, k + 1, c]
                    + w011 * vol[i, j + 1, k + 1, c]
                    + w111 * vol[i + 1, j + 1, k + 1, c]
                )
        for c in range(n_c):
            out[c, p] = acc[c] * step
    return out
