"""What ACT's extra tokens are made of: each view's calibration as a short vector of numbers
that mean the same in every scan (``camera_features``), and the in-plane shift of a view as a
change of its projection matrix (``shifted``)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import rq

CAMERA_FEATURES = 14  # rotation (9), intrinsics (4), source distance (1)
_SAME_AXIS_DEG = 5.0  # views whose principal axes are this close share one direction (no isocentre)


def decompose(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 3x4 projection matrix -> (K with K[2, 2] = 1 and a positive diagonal, R a rotation,
    C the source position): P ~ K R [I | -C]. The sign of P is free, so P is turned to det > 0."""
    P = np.asarray(P, np.float64)
    if np.linalg.det(P[:, :3]) < 0:
        P = -P
    K, R = rq(P[:, :3])
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R  # D D = I: the product is unchanged, K's diagonal positive
    scale = K[2, 2]
    C = -np.linalg.solve(P[:, :3], P[:, 3])
    return K / scale, R, C


def camera_features(P: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(V, 3, 4) projection matrices of views of (H, W) pixels -> (V, 14) float32 per view: its
    rotation R (the rows: image u, image v and beam directions in the scan's patient axes), focal
    lengths over the image size, the principal point's offset from the image centre over the
    size, and the source's distance from the isocentre (the point nearest every view's principal
    axis) in metres; 0 when all views look along one direction (e.g. a view and its crop).

    The scan's own origin never enters, so a token means the same in every scan."""
    h, w = size
    parts = [decompose(p) for p in np.asarray(P, np.float64)]
    beams = np.stack([R[2] for _, R, _ in parts])
    centres = np.stack([C for _, _, C in parts])
    cos = np.clip(beams @ beams.T, -1.0, 1.0)
    spread = np.degrees(np.arccos(np.abs(cos))).max()
    if spread >= _SAME_AXIS_DEG:  # least squares: sum_i (I - d_i d_i^T)(x - C_i) = 0
        proj = np.eye(3)[None] - beams[:, :, None] * beams[:, None, :]
        iso = np.linalg.solve(proj.sum(0), np.einsum("vij,vj->i", proj, centres))
        dist = np.linalg.norm(centres - iso, axis=1) / 1000.0
    else:
        dist = np.zeros(len(parts))
    out = [
        np.concatenate([R.ravel(), [K[0, 0] / w, K[1, 1] / h, K[0, 2] / w - 0.5, K[1, 2] / h - 0.5, d]])
        for (K, R, _), d in zip(parts, dist, strict=True)
    ]
    return np.asarray(out, np.float32)


def shifted(P: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """(V, 3, 4) projection matrices of views whose images moved by (du, dv) pixels (``augment``'s
    shifts): a point at pixel (u, v) now shows at (u + du, v + dv)."""
    T = np.tile(np.eye(3), (len(P), 1, 1))
    T[:, 0, 2], T[:, 1, 2] = shifts[:, 0], shifts[:, 1]
    return T @ np.asarray(P, np.float64)
