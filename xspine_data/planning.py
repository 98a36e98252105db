"""Plan the two transpedicular trajectories of one vertebra.

1. Fit the level's shape model to the vertebra mesh (pose, coefficients,
   RMSE); the fit carries the atlas's entry and target onto this vertebra.
   Where the model puts the target within ``target_wall_mm`` of the far
   cortex or past it (a shape the atlas cannot express: the coefficients
   sit at their bound), the target is drawn back along the axis by the
   vertebra's own bone, as the phantoms' ground truth is defined. A vertebra
   cut by the image's edge is fitted on what was scanned (``FieldOfView``).
2. Around each propagated trajectory, a bundle of candidates (entry offsets
   across the axis, small tilts) is ranked by its clearance profile; lines
   that leave the bone, never get the cannula fully in, or keep a mean wall
   distance under the minimum are dropped; the best of the rest is checked
   exactly (point-to-triangle distances, fcl cylinder collision) and kept.
3. The pedicle isthmus is cut along the kept (or, if none, the propagated) axis.

Angles are reported in the vertebra's own frame, which the fitted pose
gives: transverse = medial convergence from the sagittal plane, sagittal =
caudal tilt from the axial plane (positive: the axis descends going anterior),
as in the adult morphometry of ``anatomy/morphometry.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import PlanParams
from .geometry.corridor import (
    REASONS,
    BoneSurface,
    Corridor,
    CorridorRules,
    candidate_bundle,
    evaluate_exact,
    evaluate_fast,
    refine_entry,
)
from .geometry.pedicle import Isthmus, find_isthmus
from .geometry.ssm import FieldOfView, ShapeModel, SsmFit, fit_ssm

SIDES = ("left", "right")
#: side -> sign of the patient-right axis (x) of the vertebra frame
SIDE_SIGN = {"left": -1.0, "right": 1.0}


@dataclass
class SidePlan:
    """One pedicle's outcome (world RAS+ mm)."""

    side: str
    accepted: bool
    reason: str
    reference_entry: np.ndarray
    reference_target: np.ndarray
    corridor: Corridor
    n_candidates: int
    n_valid: int
    offset_mm: float
    tilt_deg: float
    transverse_deg: float
    sagittal_deg: float
    isthmus: Isthmus | None


def rules_of(params: PlanParams) -> CorridorRules:
    return CorridorRules(
        radius_mm=params.cannula_radius_mm,
        min_mean_wall_mm=params.min_mean_wall_mm,
        max_dock_mm=params.max_dock_mm,
        max_entry_shift_mm=params.max_entry_shift_mm,
        step_mm=params.step_mm,
    )


def vertebra_angles(direction: np.ndarray, pose: np.ndarray, side: str) -> tuple[float, float]:
    """(transverse, sagittal) degrees of a world direction in the vertebra frame of ``pose``."""
    d = pose[:3, :3].T @ direction
    d = d / np.linalg.norm(d)
    transverse = np.degrees(np.arctan2(-SIDE_SIGN[side] * d[0], d[1]))
    sagittal = np.degrees(np.arcsin(np.clip(-d[2], -1.0, 1.0)))
    return float(transverse), float(sagittal)


def plan_vertebra(
    model: ShapeModel,
    vertices: np.ndarray,
    faces: np.ndarray,
    params: PlanParams,
    seed: int = 0,
    seen: FieldOfView | None = None,
) -> tuple[SsmFit, list[SidePlan]]:
    """Fit, propagate, search and check both pedicles of one vertebra mesh (``seen``: the image's
    field of view, for a vertebra its edge cuts)."""
    fit = fit_ssm(
        model,
        vertices,
        faces,
        regularisation=params.fit_regularisation,
        residual_sigma_mm=params.residual_sigma_mm,
        seed=seed,
        seen=seen,
    )
    surface = BoneSurface(vertices, faces)
    rules = rules_of(params)
    out = []
    for i, side in enumerate(SIDES):
        entry0, target0 = fit.landmarks[2 * i], fit.landmarks[2 * i + 1]
        sp = _plan_side(surface, fit, side, entry0, target0, params, rules)
        typical = float(np.linalg.norm(model.mean_landmarks[2 * i + 1] - model.mean_landmarks[2 * i]))
        if sp.accepted and sp.corridor.length_mm < params.min_length_share * typical:
            sp.accepted = False
            sp.reason = (
                f"trajectory {sp.corridor.length_mm:.1f} mm long, "
                f"under {params.min_length_share:g} x the atlas mean {typical:.1f} mm (implausible fit)"
            )
        out.append(sp)
    if fit.rmse_mm > params.max_fit_rmse_mm:
        why = f"SSM fit RMSE {fit.rmse_mm:.2f} mm above {params.max_fit_rmse_mm} mm (mesh unlike the level's model)"
        for sp in out:
            sp.accepted, sp.reason = False, why
    return fit, out


def _plan_side(
    surface: BoneSurface, fit: SsmFit, side: str, entry0, target0, params: PlanParams, rules: CorridorRules
) -> SidePlan:
    axis = target0 - entry0
    propagated = float(np.linalg.norm(axis))
    d0 = axis / propagated
    length = target_depth(surface, entry0, d0, propagated, params.target_wall_mm, rules.step_mm)
    radius = params.offset_mm
    while True:  # widen the bundle only when nothing within the tighter one passes
        found = _search(surface, entry0, d0, length, radius, params, rules)
        if found[1] or radius >= params.offset_max_mm - 1e-9 or params.offset_mm <= 0:
            break
        radius = min(radius + params.offset_mm, params.offset_max_mm)
    (pts, dirs, offs, tilts, entry_s, reason), accepted, j, n_valid, why, corridor = found
    if corridor is None:  # the reported (best, failing) line, measured exactly for the table
        e = refine_entry(surface, pts[j], dirs[j], entry_s[j], rules.step_mm) if reason[j] not in (1, 2) else entry_s[j]
        corridor = evaluate_exact(surface, pts[j], dirs[j], min(e, length - rules.step_mm), length, rules)
    transverse, sagittal = vertebra_angles(corridor.direction, fit.pose, side)
    isthmus = find_isthmus(surface.mesh, corridor.entry, corridor.direction, corridor.length_mm, fit.pose[:3, 2])
    return SidePlan(
        side=side,
        accepted=accepted,
        reason="" if accepted else why,
        reference_entry=entry0,
        reference_target=target0,
        corridor=corridor,
        n_candidates=len(pts),
        n_valid=n_valid,
        offset_mm=float(np.hypot(*offs[j])),
        tilt_deg=float(np.hypot(*tilts[j])),
        transverse_deg=transverse,
        sagittal_deg=sagittal,
        isthmus=isthmus,
    )


def target_depth(surface: BoneSurface, entry, direction, length: float, wall_mm: float, step_mm: float) -> float:
    """The propagated depth ``length``, or, where the target there has less than ``wall_mm`` of
    bone round it, the deepest point walking back (no farther than half-way) that has it."""
    if wall_mm <= 0:
        return length
    s = np.arange(length, length / 2, -step_mm)
    c = surface.clearance_fast(entry + s[:, None] * direction)
    ok = np.nonzero(c >= wall_mm)[0]
    return float(s[ok[0]]) if len(ok) else length


def _search(surface: BoneSurface, entry0, d0, length: float, radius: float, params: PlanParams, rules: CorridorRules):
    """Screen a bundle of offset radius ``radius``; exactly re-check the best.

    Returns (bundle arrays), accepted, chosen index, number passing the screen,
    why not, and the kept line's exact Corridor (None when none passed)."""
    pts, dirs, offs, tilts = candidate_bundle(
        entry0, d0, radius, params.offset_step_mm, params.tilt_deg, params.tilt_step_deg
    )
    entry_s, dock_s, mean, mn, score, reason = evaluate_fast(surface, pts, dirs, 0.0, length, rules, params.rank_cap_mm)
    valid = np.nonzero(reason == 0)[0]
    chosen, accepted, why, kept = None, False, "", None
    for j in valid[np.argsort(-score[valid], kind="stable")][: params.exact_checks]:
        e = refine_entry(surface, pts[j], dirs[j], entry_s[j], rules.step_mm)
        c = evaluate_exact(surface, pts[j], dirs[j], e, length, rules)
        if not c.reason:
            chosen, accepted, kept = j, True, c
            break
        if chosen is None:
            chosen, why = j, c.reason
    if chosen is None:  # nothing passed the fast screen: report the best-ranked line and why it failed
        chosen = int(np.argmax(np.where(np.isfinite(mn), mean, -np.inf)))
        why = REASONS[int(reason[chosen])]
    if not accepted:
        why = (
            f"none of {len(pts)} candidates within {radius:g} mm acceptable "
            f"({len(valid)} passed the screen); best: {why}"
        )
    return (pts, dirs, offs, tilts, entry_s, reason), accepted, int(chosen), int(len(valid)), why, kept
