"""Straight cannula corridors through a vertebra mesh: wall distance and breach.

A corridor is the line through an entry point along a unit direction, up to
a target depth. Along it, the *wall distance* (clearance) at a point is its
distance to the vertebra's surface, positive inside the bone. The cannula is
a cylinder of radius ``radius_mm`` (2 mm diameter when graded); it has
*entered* the bone where the clearance first reaches that radius, and it
*breaches* if the cylinder between that depth and the target touches the
surface anywhere.

Two kinds of query, used for what each is good at:

- ranking many candidates: clearance from a k-d tree over the mesh vertices
  with the sign from the nearest vertex normal (an upper bound of the true
  distance, by about edge^2 / (8 d): ~0.03 mm at 1 mm from a 0.5 mm mesh,
  ~0.3 mm from a 1.5 mm one), so the screen can pass lines the exact check
  then refuses, never the reverse;
- deciding: the exact point-to-triangle distance (trimesh) for the reported
  wall distances, and a python-fcl collision of the solid cylinder against
  the triangle BVH for the breach (exact, no sampling between points).
"""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np
import trimesh
from scipy.spatial import cKDTree


@dataclass
class Corridor:
    """One evaluated straight trajectory (world RAS+ mm).

    point : (3,) a point on the line (the candidate's anchor);
    direction : (3,) unit, pointing into the bone (insertion direction);
    entry, target : (3,) where the line enters the bone and where it ends;
    depth_in_mm : distance from entry to where the cylinder is fully inside;
    mean_wall_mm, min_wall_mm : clearance along [entry + depth_in, target];
    breach : the cylinder touches the surface in that span;
    reason : why it is not acceptable ("" when it is).
    """

    point: np.ndarray
    direction: np.ndarray
    entry: np.ndarray
    target: np.ndarray
    depth_in_mm: float
    mean_wall_mm: float
    min_wall_mm: float
    breach: bool
    reason: str = ""

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.target - self.entry))


class BoneSurface:
    """A closed vertebra mesh prepared for clearance and collision queries.

    vertices : (N, 3) float64 world mm; faces : (M, 3) int, outward."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
        self.normals = np.asarray(self.mesh.vertex_normals)
        self.tree = cKDTree(self.mesh.vertices)
        bvh = fcl.BVHModel()
        bvh.beginModel(len(self.mesh.vertices), len(self.mesh.faces))
        bvh.addSubModel(self.mesh.vertices, self.mesh.faces)
        bvh.endModel()
        self._fcl = fcl.CollisionObject(bvh, fcl.Transform())

    def clearance_fast(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) -> (...) approximate signed clearance, mm, positive inside."""
        d, j = self.tree.query(points)
        outward = np.einsum("...k,...k->...", points - self.mesh.vertices[j], self.normals[j])
        return np.where(outward > 0, -d, d)

    def clearance_exact(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) -> (n,) exact distance to the triangles, signed (positive inside).

        The sign comes from the closest triangle's normal; where the closest
        point is on an edge or corner that normal can mislead, so where it
        disagrees with the nearest vertex's normal a ray test decides."""
        closest, dist, tri = trimesh.proximity.closest_point(self.mesh, points)
        inside = np.einsum("ij,ij->i", points - closest, self.mesh.face_normals[tri]) <= 0
        unsure = inside != (self.clearance_fast(points) > 0)
        if unsure.any():
            inside[unsure] = self.mesh.contains(points[unsure])
        return np.where(inside, dist, -dist)

    def cylinder_hits(self, start: np.ndarray, end: np.ndarray, radius: float) -> bool:
        """Does the solid cylinder of ``radius`` from ``start`` to ``end`` touch the surface?"""
        axis = end - start
        length = float(np.linalg.norm(axis))
        if length < 1e-9:
            return False
        z = axis / length
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z], axis=1)  # columns: cylinder frame in world
        cyl = fcl.CollisionObject(fcl.Cylinder(radius, length), fcl.Transform(rot, (start + end) / 2))
        return bool(fcl.collide(self._fcl, cyl, fcl.CollisionRequest(), fcl.CollisionResult()))


@dataclass(frozen=True)
class CorridorRules:
    """What makes a corridor acceptable.

    radius_mm : cannula radius (1 mm: the graded 2 mm cylinder).
    min_mean_wall_mm : reject below this mean clearance.
    max_dock_mm : the cylinder must be fully inside within this depth of the entry.
    max_entry_shift_mm : the entry may lie at most this much deeper or shallower
        along the line than the reference entry (farther means the line leaves
        the bone on the way, or misses the posterior cortex).
    step_mm : sampling step along the line for the clearance profile.
    """

    radius_mm: float = 1.0
    min_mean_wall_mm: float = 1.0
    max_dock_mm: float = 6.0
    max_entry_shift_mm: float = 6.0
    step_mm: float = 0.5


def profile_depths(rules: CorridorRules, start: float, stop: float) -> np.ndarray:
    return np.arange(start, stop + 1e-9, rules.step_mm)


def evaluate_fast(
    surface: BoneSurface,
    points: np.ndarray,
    directions: np.ndarray,
    entry_depth: float,
    target_depth: float,
    rules: CorridorRules,
    cap_mm: float = 0.0,
):
    """Rank a bundle of lines by their approximate clearance profiles, vectorised.

    points, directions : (C, 3); depths are along each line from its point
    (the reference entry sits at ``entry_depth``, the target at ``target_depth``).
    Returns per line: entry depth, dock depth, mean and min clearance, a
    ranking score (the mean of the clearance capped at ``cap_mm``; the plain
    mean when 0) and a reason code (0 ok, 1 target outside, 2 entry shifted,
    3 no dock, 4 wall, 5 touches, 6 re-enters).
    """
    s = profile_depths(rules, entry_depth - rules.max_entry_shift_mm, target_depth)
    pts = points[:, None, :] + s[None, :, None] * directions[:, None, :]
    c = surface.clearance_fast(pts)  # (C, S)
    inside = c > 0
    n = len(s)
    # the inside run that holds the target, walked back to its start = the entry
    out_before = np.where(~inside, np.arange(n)[None, :], -1)
    last_out = np.max(out_before, axis=1)
    i_entry = last_out + 1
    reason = np.zeros(len(points), np.int8)
    reason[~inside[:, -1]] = 1
    entry_s = s[np.minimum(i_entry, n - 1)]
    reason[(reason == 0) & (np.abs(entry_s - entry_depth) > rules.max_entry_shift_mm - 1e-9) & (last_out >= 0)] = 2
    reason[(reason == 0) & (last_out < 0)] = 2  # inside all the way back: no posterior cortex found
    before = np.arange(n)[None, :] < last_out[:, None]
    reason[(reason == 0) & (inside & before).any(axis=1)] = 6  # bone before the entry: the line leaves and re-enters
    dock_ok = (c >= rules.radius_mm) & (np.arange(n)[None, :] >= i_entry[:, None])
    i_dock = np.where(dock_ok.any(axis=1), np.argmax(dock_ok, axis=1), n)
    dock_s = np.where(i_dock < n, s[np.minimum(i_dock, n - 1)], np.inf)
    reason[(reason == 0) & (dock_s - entry_s > rules.max_dock_mm)] = 3
    span = np.arange(n)[None, :] >= i_dock[:, None]
    cnt = np.maximum(span.sum(axis=1), 1)
    mean = np.where(span, c, 0).sum(axis=1) / cnt
    mn = np.where(span, c, np.inf).min(axis=1)
    score = np.where(span, np.minimum(c, cap_mm) if cap_mm > 0 else c, 0).sum(axis=1) / cnt
    reason[(reason == 0) & (mean < rules.min_mean_wall_mm)] = 4
    reason[(reason == 0) & (mn < rules.radius_mm)] = 5
    return entry_s, dock_s, mean, mn, score, reason


REASONS = {
    1: "target outside the bone",
    2: "entry too far from the propagated one along the line (no posterior cortex there)",
    3: "cannula not fully in the bone within the docking depth",
    4: "mean wall distance below the minimum",
    5: "cylinder leaves the bone between entry and target",
    6: "line crosses bone, leaves it and re-enters on the way to the target",
}


def evaluate_exact(
    surface: BoneSurface,
    point: np.ndarray,
    direction: np.ndarray,
    entry_s: float,
    target_s: float,
    rules: CorridorRules,
) -> Corridor:
    """Exact clearance profile, docking depth and fcl breach of one line (depths from ``point``).

    The cannula docks at the first exact sample from the entry whose
    clearance reaches its radius; wall distances run from there to the target."""
    s = profile_depths(rules, entry_s, target_s)
    c = surface.clearance_exact(point + s[:, None] * direction)
    entry, target = point + entry_s * direction, point + target_s * direction
    docked = np.nonzero((c >= rules.radius_mm) & (s - entry_s <= rules.max_dock_mm))[0]
    if len(docked) == 0:
        return Corridor(
            point, direction, entry, target, float(rules.max_dock_mm), float(c.mean()), float(c.min()), True, REASONS[3]
        )
    i = docked[0]
    dock_s, c = s[i], c[i:]
    breach = surface.cylinder_hits(point + dock_s * direction, target, rules.radius_mm)
    mean, mn = float(c.mean()), float(c.min())
    reason = ""
    if mean < rules.min_mean_wall_mm:
        reason = REASONS[4]
    elif breach or mn < rules.radius_mm:
        reason = REASONS[5]
    return Corridor(point, direction, entry, target, float(dock_s - entry_s), mean, mn, bool(breach), reason)


def refine_entry(surface: BoneSurface, point: np.ndarray, direction: np.ndarray, entry_s: float, step: float) -> float:
    """Entry depth to 0.01 mm: bisect the exact clearance's sign change in [entry_s - step, entry_s]."""
    lo, hi = entry_s - step, entry_s
    for _ in range(10):
        mid = (lo + hi) / 2
        if surface.clearance_exact((point + mid * direction)[None])[0] > 0:
            hi = mid
        else:
            lo = mid
    return hi


def candidate_bundle(
    entry: np.ndarray,
    direction: np.ndarray,
    offset_mm: float,
    offset_step_mm: float,
    tilt_deg: float,
    tilt_step_deg: float,
):
    """Lines around a reference (entry, direction): entry offsets in the plane
    across the axis (a disc of radius ``offset_mm``) times tilts of the axis
    (a cone of half-angle ``tilt_deg``), each tilt pivoting about its entry.

    Returns points (C, 3), directions (C, 3), offsets (C, 2) mm and tilts (C, 2) deg.
    The reference itself is candidate 0."""
    u = np.cross(direction, [0.0, 0.0, 1.0])
    if np.linalg.norm(u) < 1e-6:
        u = np.cross(direction, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(direction, u)
    offs = _disc(offset_mm, offset_step_mm)
    tilts = _disc(tilt_deg, tilt_step_deg)
    pts, dirs, o_out, t_out = [], [], [], []
    for t in tilts:
        a, b = np.deg2rad(t)
        d = direction + np.tan(a) * u + np.tan(b) * v
        d /= np.linalg.norm(d)
        for o in offs:
            pts.append(entry + o[0] * u + o[1] * v)
            dirs.append(d)
            o_out.append(o)
            t_out.append(t)
    return np.array(pts), np.array(dirs), np.array(o_out), np.array(t_out)


def _disc(radius: float, step: float) -> np.ndarray:
    """Grid points (n, 2) within a disc, the centre first."""
    if radius <= 0 or step <= 0:
        return np.zeros((1, 2))
    k = int(np.floor(radius / step + 1e-9))
    g = np.arange(-k, k + 1) * step
    xy = np.array([(a, b) for a in g for b in g if a * a + b * b <= radius * radius + 1e-9])
    order = np.argsort(np.hypot(xy[:, 0], xy[:, 1]), kind="stable")
    return xy[order]
