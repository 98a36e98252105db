"""Gertzbein-Robbins grading of a cannula against a vertebra mesh, for any trajectory.

The cannula is graded as a cylinder of ``radius_mm`` (1 mm: the study's
2 mm diameter) around its axis, the tip at the pose origin and the shaft
along -z (DESIGN's cannula frame). Along the axis, with the signed
clearance c (distance to the mesh, positive inside; ``BoneSurface``):

- entry: the first axis point inside the bone, coming from the shaft
  (within ``reach_mm``). A path that enters bone, leaves it and re-enters
  (in-out-in: through a process and across a gap into the pedicle, or out
  of the pedicle into the canal and back into the body) is graded by how
  far the cylinder leaves the bone in between: the gap is a breach;
- docking: the first point after the entry where the whole cylinder is in
  the bone (c >= radius), or ``dock_mm`` past the entry if it never is
  there (as the plan stage docks: the entry zone, where the cannula goes
  through the cortex by design, is not a breach);
- breach: max over the axis from docking to the tip of (radius - c), at
  least 0: how far the cylinder reaches outside the cortical surface
  (exact for a locally flat wall).

Grades, half-open and in mm (the modern A-E scale; the study writes B <=
2, here B is [tol, 2)): A < ``tol_mm`` (0.1: mesh faceting), B [tol, 2),
C [2, 4), D [4, 6), E >= 6; E also for an extra-pedicular path (the axis
crosses the pedicle's isthmus plane outside its outline, whether or not it
is in bone there). A cannula whose axis never enters the bone (its wall
at most grazing the cortex), or whose tip is less than ``min_insert_mm``
(10) past the entry or short of the docking depth, is ``inserted = False``:
graded E and never acceptable. Acceptable = A or B. Also reported: the direction of the
worst breach in the vertebra's frame (medial, lateral, superior, inferior,
anterior, posterior), the entry's distance from the reference entry and
the axis's angle from the reference axis.

Complete insertion: a Gertzbein-Robbins grade looks at the wall only, so a
cannula that stops early in the pedicle, or runs past its target while its
tip stays in bone, grades A. ``complete`` asks more: acceptable, and the
tip within ``COMPLETE_MM`` (5) of the planned target depth, measured along
the planned axis (``depth_error_mm``: negative short of the target,
positive past it). ``target_mm`` is the tip's distance from the planned
target (depth and sideways together).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xspine_data.geometry.corridor import BoneSurface

GRADES = ("A", "B", "C", "D", "E")
BOUNDS_MM = (2.0, 4.0, 6.0)  # B | C | D | E lower edges (A ends at tol_mm)
#: a complete insertion ends acceptable with the tip within this of the planned target depth, mm
COMPLETE_MM = 5.0


@dataclass(frozen=True)
class GradeResult:
    grade: str
    acceptable: bool
    breach_mm: float
    direction: str  # of the worst breach ("" without one)
    inserted: bool
    extra_pedicular: bool
    entry_mm: float  # actual entry on the bone surface vs the reference entry (nan if never entered)
    angle_deg: float  # cannula axis vs the reference axis
    depth_mm: float  # tip depth past the entry
    target_mm: float  # tip to the planned target, mm
    depth_error_mm: float  # tip depth along the planned axis minus the planned depth (< 0: short), mm
    complete: bool  # acceptable and |depth_error_mm| <= COMPLETE_MM

    def to_row(self) -> dict:
        """The grading columns of an eval table row (``evaluate.EVAL_SCHEMA``'s names)."""
        row = dict(self.__dict__)
        row["breach_direction"] = row.pop("direction")
        return row


def grade_of(breach_mm: float, tol_mm: float = 0.1) -> str:
    """A-E from the breach distance, half-open boundaries."""
    if breach_mm < tol_mm:
        return "A"
    return GRADES[1 + int(np.searchsorted(BOUNDS_MM, breach_mm, side="right"))]


def breach_direction(normal: np.ndarray, frame: np.ndarray, side: str) -> str:
    """The outward normal at the worst breach, named in the vertebra frame (x right, y anterior, z superior)."""
    local = frame[:3, :3].T @ normal
    k = int(np.argmax(np.abs(local)))
    if k == 0:
        towards_right = local[0] > 0
        medial = towards_right if side == "left" else not towards_right
        return "medial" if medial else "lateral"
    if k == 1:
        return "anterior" if local[1] > 0 else "posterior"
    return "superior" if local[2] > 0 else "inferior"


def grade(
    surface: BoneSurface,
    pose: np.ndarray,
    side: str,
    frame: np.ndarray,
    reference_entry: np.ndarray,
    reference_target: np.ndarray,
    isthmus: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    radius_mm: float = 1.0,
    dock_mm: float = 6.0,
    step_mm: float = 0.25,
    reach_mm: float = 120.0,
    tol_mm: float = 0.1,
    min_insert_mm: float = 10.0,
) -> GradeResult:
    """Grade the cannula at ``pose`` (4, 4, tip at the origin, +z the insertion direction).

    frame : the vertebra's pose (plan store ``pose``: x right, y anterior, z superior);
    isthmus : (outline (P, 3), centre (3,), normal (3,)) of this side's pedicle isthmus, if known."""
    tip, axis = pose[:3, 3], pose[:3, 2] / np.linalg.norm(pose[:3, 2])
    planned = float(np.linalg.norm(reference_target - reference_entry))
    ref_axis = (reference_target - reference_entry) / planned
    angle = float(np.rad2deg(np.arccos(np.clip(axis @ ref_axis, -1.0, 1.0))))
    target_mm = float(np.linalg.norm(tip - reference_target))
    depth_error = float((tip - reference_entry) @ ref_axis - planned)
    missed = (target_mm, depth_error, False)  # not inserted: never complete
    s = np.arange(-reach_mm, 0.0 + 1e-9, step_mm)  # along the axis, from the shaft (-reach) to the tip (0)
    pts = tip + s[:, None] * axis
    c = surface.clearance_exact(pts)
    inside = np.nonzero(c > 0)[0]
    if len(inside) == 0:  # the axis never enters the bone (at most the wall grazes it): not inserted
        return GradeResult("E", False, float("nan"), "", False, False, float("nan"), angle, 0.0, *missed)
    i0 = inside[0]
    entry = _refine(surface, pts[i0 - 1] if i0 > 0 else pts[i0], pts[i0], 0.0)
    entry_s = float((entry - tip) @ axis)
    depth = -entry_s
    docked = np.nonzero((c >= radius_mm) & (s >= entry_s) & (s <= entry_s + dock_mm))[0]
    dock_s = s[docked[0]] if len(docked) else entry_s + dock_mm
    entry_mm = float(np.linalg.norm(entry - reference_entry))
    if dock_s > 0 or depth < min_insert_mm:  # docked at most: not inserted
        return GradeResult("E", False, float("nan"), "", False, False, entry_mm, angle, depth, *missed)
    part = s >= dock_s
    over = radius_mm - c[part]
    k = int(np.argmax(over))
    breach = float(max(over[k], 0.0))
    direction = ""
    if breach >= tol_mm:
        import trimesh

        p = pts[part][k]
        _, _, tri = trimesh.proximity.closest_point(surface.mesh, p[None])
        direction = breach_direction(surface.mesh.face_normals[tri[0]], frame, side)
    extra = _misses_isthmus(tip, axis, entry, isthmus) if isthmus is not None else False
    g = "E" if extra else grade_of(breach, tol_mm)
    ok = g in ("A", "B")
    complete = ok and abs(depth_error) <= COMPLETE_MM
    return GradeResult(
        g, ok, breach, direction, True, bool(extra), entry_mm, angle, depth, target_mm, depth_error, complete
    )


def _refine(surface: BoneSurface, outside: np.ndarray, inside: np.ndarray, level: float, iters: int = 12) -> np.ndarray:
    """Where the clearance crosses ``level`` between two axis points (bisection)."""
    lo, hi = outside, inside
    for _ in range(iters):
        mid = (lo + hi) / 2
        if surface.clearance_exact(mid[None])[0] > level:
            hi = mid
        else:
            lo = mid
    return hi


def _misses_isthmus(tip: np.ndarray, axis: np.ndarray, entry: np.ndarray, isthmus) -> bool:
    """Does the cannula's line, up to its tip, cross the isthmus plane outside the isthmus outline?"""
    from shapely.geometry import Point, Polygon

    outline, centre, normal = (np.asarray(a, float) for a in isthmus)
    n = normal / np.linalg.norm(normal)
    denom = axis @ n
    if abs(denom) < 1e-9 or len(outline) < 3:
        return False
    t = ((centre - tip) @ n) / denom  # tip + t axis on the plane (t <= 0: behind the tip)
    if t > 0.0:
        return False  # the tip has not reached the plane yet
    # no lower bound at the entry: a path that passes beside the pedicle and enters the bone
    # only at the body crosses the plane before its entry, and is extra-pedicular all the same
    hit = tip + t * axis
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    poly = Polygon(np.c_[(outline - centre) @ u, (outline - centre) @ v])
    return not poly.buffer(1e-6).contains(Point((hit - centre) @ u, (hit - centre) @ v))
