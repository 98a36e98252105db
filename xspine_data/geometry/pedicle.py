"""The pedicle isthmus: the narrowest cross-section of the pedicle.

Cuts the vertebra mesh with planes across a trajectory's axis, from just
inside the entry to partway into the body, keeps in each cut the bone region
the axis passes through (trimesh sections as shapely polygons, holes included), and
returns the cut whose width across the axis is smallest. Width is measured
along the in-plane direction perpendicular to the vertebra's superior axis
(mediolateral, as pedicle width is measured on axial CT), height along the
other in-plane direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
import trimesh


@dataclass
class Isthmus:
    """World RAS+ mm.

    centre : (3,) centroid of the cross-section; normal : (3,) plane normal
    (the trajectory direction); width_mm / height_mm : extents along
    ``across`` (mediolateral) and ``up`` in the plane; area_mm2;
    depth_mm : distance from the entry along the axis;
    polygon : (P, 3) outline of the cross-section (closed: first = last).
    """

    centre: np.ndarray
    normal: np.ndarray
    across: np.ndarray
    up: np.ndarray
    width_mm: float
    height_mm: float
    area_mm2: float
    depth_mm: float
    polygon: np.ndarray


def plane_axes(direction: np.ndarray, superior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """In-plane unit axes across ``direction``: mediolateral (across) and the one closest to ``superior``."""
    across = np.cross(direction, superior)
    across /= np.linalg.norm(across)
    up = np.cross(across, direction)
    return across, up


def cross_section(mesh: trimesh.Trimesh, origin: np.ndarray, normal: np.ndarray, across: np.ndarray, up: np.ndarray):
    """The bone region of the cut through ``origin`` that holds it (a shapely Polygon in (across, up) mm), or None."""
    section = mesh.section(plane_normal=normal, plane_origin=origin)
    if section is None:
        return None
    to_plane = np.eye(4)
    to_plane[:3, :3] = np.stack([across, up, np.cross(across, up)])  # rows: a right-handed in-plane frame
    to_plane[:3, 3] = -to_plane[:3, :3] @ origin
    planar, _ = section.to_2D(to_2D=to_plane)
    axis = shapely.Point(0.0, 0.0)
    holding = [p for p in planar.polygons_full if p.contains(axis)]
    return holding[0] if holding else None


def find_isthmus(
    mesh: trimesh.Trimesh,
    entry: np.ndarray,
    direction: np.ndarray,
    length_mm: float,
    superior: np.ndarray,
    start_mm: float = 3.0,
    stop_share: float = 0.6,
    step_mm: float = 0.5,
) -> Isthmus | None:
    """Narrowest cut across the axis in [entry + start_mm, entry + stop_share * length]."""
    across, up = plane_axes(direction, superior)
    best = None
    for t in np.arange(start_mm, stop_share * length_mm + 1e-9, step_mm):
        origin = entry + t * direction
        poly = cross_section(mesh, origin, direction, across, up)
        if poly is None:
            continue
        x0, y0, x1, y1 = poly.bounds
        if best is None or x1 - x0 < best[0]:
            best = (x1 - x0, y1 - y0, t, poly, origin)
    if best is None:
        return None
    width, height, t, poly, origin = best
    c = poly.centroid
    ring = np.asarray(poly.exterior.coords)
    to_world = lambda uv: origin + uv[..., :1] * across + uv[..., 1:2] * up  # noqa: E731
    return Isthmus(
        centre=to_world(np.array([c.x, c.y])),
        normal=direction.copy(),
        across=across,
        up=up,
        width_mm=float(width),
        height_mm=float(height),
        area_mm2=float(poly.area),
        depth_mm=float(t),
        polygon=to_world(ring),
    )
