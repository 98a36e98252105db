"""Triangulation of a 3-D point from its pixels in calibrated views.

Views are 3x4 projection matrices P = K [R | t] (world mm -> homogeneous
pixels, ``sim.projector.Camera.P``; K's last row is (0, 0, 1), so the third
coordinate of P X is the point's depth in mm). ``triangulate`` solves the
linear (DLT) system of Hartley & Zisserman (Multiple View Geometry, 12.2)
by SVD, then refines the point by least squares on the reprojection error
in pixels (scipy's Levenberg-Marquardt). Its residuals, converted to mm at
the point's depth, are the estimate's confidence: views that disagree
give a large residual.

A pair of views sharing a source (a C-arm view and its crop) constrains a
point only along one ray: ``baseline_deg`` (the widest angle between the
rays that see it) says whether the point is fixed in depth at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Triangulation:
    """point : (3,) world mm; residual_px : (n,) reprojection error per view;
    residual_mm : RMS of those errors in mm at the point's depth;
    baseline_deg : widest angle between the views' rays to the point."""

    point: np.ndarray
    residual_px: np.ndarray
    residual_mm: float
    baseline_deg: float


def camera_centres(P: np.ndarray) -> np.ndarray:
    """(n, 3) world mm: each view's source (the null vector of its P (n, 3, 4))."""
    return np.stack([-np.linalg.solve(p[:, :3], p[:, 3]) for p in P])


def baseline_deg(P: np.ndarray, point: np.ndarray) -> float:
    """The widest angle (degrees) between the rays from views P (n, 3, 4) to ``point`` (3,)."""
    rays = point - camera_centres(P)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip(rays @ rays.T, -1.0, 1.0).min())))


def project(P: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(n, 2) pixels of a world point (3,) in views P (n, 3, 4)."""
    h = P @ np.append(point, 1.0)
    return h[:, :2] / h[:, 2:3]


def dlt(P: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(3,) the linear estimate from views P (n, 3, 4) and pixels uv (n, 2), n >= 2.

    Rows are scaled to unit norm (Hartley's normalisation in spirit: pixel
    scales of full views and crops differ by up to 4x)."""
    rows = np.concatenate([uv[:, :1] * P[:, 2] - P[:, 0], uv[:, 1:2] * P[:, 2] - P[:, 1]])
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(rows)
    x = vt[-1]
    return x[:3] / x[3]


class DegenerateViews(ValueError):
    """The views fix no point: the linear estimate lies at infinity or at a source (views
    sharing a source whose pixels agree constrain only a ray)."""


def triangulate(P: np.ndarray, uv: np.ndarray) -> Triangulation:
    """The point seen at ``uv`` (n, 2) in views ``P`` (n, 3, 4), n >= 2, refined by reprojection;
    ``DegenerateViews`` when the linear estimate is not in front of every view."""
    from scipy.optimize import least_squares

    P, uv = np.asarray(P, float), np.asarray(uv, float)
    if len(P) < 2 or len(P) != len(uv):
        raise ValueError(
            f"Expected at least two views with one pixel each. Got {len(P)} views and {len(uv)} pixels instead."
        )
    with np.errstate(divide="ignore", invalid="ignore"):
        x0 = dlt(P, uv)
    if not np.all(np.isfinite(x0)) or np.min(P[:, 2] @ np.append(x0, 1.0)) <= 1.0:
        raise DegenerateViews(f"no point in front of all {len(P)} views fits these pixels")

    def residuals(x: np.ndarray) -> np.ndarray:
        h = P @ np.append(x, 1.0)
        if np.min(h[:, 2]) <= 1e-6:  # a step of the solver behind a source: as far off as can be
            return np.full(uv.size, 1e9)
        return (h[:, :2] / h[:, 2:3] - uv).ravel()

    fit = least_squares(residuals, x0, method="lm", x_scale=1.0)
    x = fit.x
    res = np.linalg.norm(project(P, x) - uv, axis=1)
    depth = P[:, 2] @ np.append(x, 1.0)  # mm (K's last row is (0, 0, 1))
    focal = np.linalg.norm(np.cross(P[:, 0, :3], P[:, 2, :3]), axis=1)  # f_x of each view, pixels
    res_mm = float(np.sqrt(np.mean((res * np.abs(depth) / focal) ** 2)))
    return Triangulation(x, res, res_mm, baseline_deg(P, x))
