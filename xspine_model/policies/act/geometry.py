"""What the landmarks a detector read mean in 3-D, in the cannula's own frame: ACT's geometry token.

The expert's action is a move in the cannula's frame (``xspine_data.motion``): while navigating,
a step along the entry minus the tip; while orienting, a turn about the shaft's axis crossed with
the planned one; while inserting, the remaining depth. Those are nearly linear in a few 3-D
vectors, but far from linear in the pixels the detector reads (a perspective division per view
and a rotation into a frame that the views only give together). A landmark policy computes them
by hand (``policies.landmarks.controller``); a transformer given pixels has to learn
triangulation from a few thousand windows. This module computes them from exactly what the
C-arm gives, the detected pixels and each view's projection matrix, so an ACT can be given them
as a token:

- each landmark is triangulated by visibility-weighted linear least squares over the views (the
  rows of the direct linear transform, each view's scaled to millimetres at its depth), about
  the isocentre with a weak pull to it, so a landmark seen along one direction only stays finite;
  its reprojection residual and the smallest eigenvalue of its normal matrix (0 when no two
  directions fix it) go in beside it;
- the cannula's frame: +z from the shaft point to the tip, +x as near the LAT beam (the patient's
  right) as is orthogonal, the robot's start convention and the landmark controller's frame;
- in that frame: the entry and the target seen from the tip, the planned axis, the turn that
  takes the shaft onto it (its sine times the axis, and its cosine), the tip's distance to the
  entry and the shaft point's distance to the tip (a check of the frame); with ``directions``
  (the recipe's) also the unit directions of the step to the entry and of the
  turn, which the expert's constant-speed moves point along, so that the network need not learn
  a division (ACT given only the vectors shrank its steps towards the mean direction and ended
  navigation millimetres off the entry);
- with ``shaft_ray`` (the recipe's), a shaft point seen along one direction only
  is put where its ray meets the sphere of the shaft's length about a fixed tip (``shaft_on_ray``),
  as the landmark controller does: the shaft point sits 30 mm back along the cannula, outside the
  LAT field for most of the approach (on the v7 val episodes' true visibilities: 48 % of the
  navigation steps see the tip from both directions but the shaft from the AP side only), and the
  linear triangulation of a point seen once is pulled to the isocentre, so the cannula's frame,
  and every feature in it, was tens of degrees off there.

Torch, batched, differentiable (a fine-tuned detector gets gradients through it); float64 inside.
``xspine_data.geometry.triangulate`` is the per-point numpy triangulation (with a nonlinear
refinement) that the landmark policy uses; this linear one runs inside ACT's forward pass, on
every window of a batch at once.
"""

from __future__ import annotations

import torch

from ..landmarks.config import ENTRY, SHAFT, TARGET, TIP

GEOMETRY_FEATURES = 23  # 3 + 3 + 3 + 3 + 1 + 1 + 1 + 4 residuals + 4 strengths
DIRECTION_FEATURES = 6  # with ``directions``: the two unit directions
_RIDGE = 1e-3  # pull to the isocentre, relative to one fully visible view's weight
_FIXED = 0.05  # strength from which two directions fix a landmark (one direction: about 0, two: 0.3-0.5)
_SEEN = 0.5  # visibility from which a view sees a landmark (the landmark policy's vis_threshold)
_CM = 10.0  # mm per unit of the features


def normalised(P: torch.Tensor) -> torch.Tensor:
    """(..., 3, 4) projection matrices scaled so that det(M) > 0 and |P[2, :3]| = 1: P[2] . (X, 1)
    is then the depth of X along the view's beam, in mm."""
    P = P.to(torch.float64)
    sign = torch.sign(torch.linalg.det(P[..., :3]))
    P = P * sign[..., None, None]
    return P / P[..., 2:3, :3].norm(dim=-1, keepdim=True)


def _sources(P: torch.Tensor) -> torch.Tensor:
    """(..., 3, 4) -> (..., 3): each view's source, the point its matrix maps to zero."""
    return -torch.linalg.solve(P[..., :3], P[..., 3:])[..., 0]


def isocentre(P: torch.Tensor) -> torch.Tensor:
    """(B, V, 3, 4) normalised matrices -> (B, 3): the point nearest every view's principal axis
    (least squares), with a weak pull to the sources' mean where the axes are parallel."""
    centres = _sources(P)  # (B, V, 3)
    beams = P[..., 2, :3]
    proj = torch.eye(3, dtype=P.dtype, device=P.device) - beams[..., :, None] * beams[..., None, :]
    lhs = proj.sum(1) + 1e-6 * torch.eye(3, dtype=P.dtype, device=P.device)
    rhs = torch.einsum("bvij,bvj->bi", proj, centres) + 1e-6 * centres.mean(1)
    return torch.linalg.solve(lhs, rhs[..., None])[..., 0]


def triangulate(uv: torch.Tensor, vis: torch.Tensor, P: torch.Tensor, iso: torch.Tensor):
    """uv (B, V, K, 2) pixels, vis (B, V, K) in [0, 1], P (B, V, 3, 4) normalised, iso (B, 3) ->
    (points (B, K, 3) mm, residual (B, K) px, strength (B, K)): the visibility-weighted linear
    triangulation of each landmark, its mean reprojection error over the views that see it,
    and the smallest eigenvalue of its normal matrix over the sum of its weights."""
    uv, vis = uv.to(P.dtype), vis.to(P.dtype)
    beam = P[..., 2:3, :3]
    rows2 = P[..., :2, :3]
    focal = (rows2 - (rows2 * beam).sum(-1, keepdim=True) * beam).norm(dim=-1).mean(-1)  # (B, V) px: fx, fy
    ph = P[..., None, :, :]  # (B, V, 1, 3, 4)
    rows = torch.stack([ph[..., 0, :] - uv[..., 0:1] * ph[..., 2, :], ph[..., 1, :] - uv[..., 1:2] * ph[..., 2, :]], -2)
    rows = rows / focal[..., None, None, None]  # (B, V, K, 2, 4): mm of error at the landmark's depth
    w = vis[..., None, None]
    a = rows[..., :3]
    b = -(rows[..., :3] @ iso[:, None, None, :, None])[..., 0] - rows[..., 3]  # about the isocentre
    eye = torch.eye(3, dtype=P.dtype, device=P.device)
    normal = ((w * a).transpose(-1, -2) @ a).sum(1)  # (B, K, 3, 3), summed over the views
    rhs = ((w * a).transpose(-1, -2) @ b[..., None]).sum(1)[..., 0]  # (B, K, 3)
    y = torch.linalg.solve(normal + _RIDGE * eye, rhs[..., None])[..., 0]
    points = iso[:, None] + y
    h = torch.einsum("bvij,bkj->bvki", P, torch.cat([points, torch.ones_like(points[..., :1])], -1))
    proj = h[..., :2] / h[..., 2:3].clamp_min(1.0)
    err = (proj - uv).norm(dim=-1)  # (B, V, K)
    total = vis.sum(1)
    residual = (vis * err).sum(1) / total.clamp_min(1e-6)
    strength = torch.linalg.eigvalsh(normal)[..., 0] / total.clamp_min(1e-6)
    return points, residual, strength


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def landmarks(uv: torch.Tensor, vis: torch.Tensor, P: torch.Tensor):
    """uv (B, V, K, 2) detected pixels, vis (B, V, K), P (B, V, 3, 4) the views' matrices ->
    (normalised P, points (B, K, 3) mm in the scan's frame, residual (B, K) px, strength (B, K))."""
    P = normalised(P)
    return (P, *triangulate(uv, vis, P, isocentre(P)))


def shaft_on_ray(
    uv: torch.Tensor, vis: torch.Tensor, P: torch.Tensor, points: torch.Tensor, strength: torch.Tensor, shaft_mm: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """uv (B, V, K, 2), vis (B, V, K), P (B, V, 3, 4) normalised, points (B, K, 3) and strength (B, K)
    triangulated -> (shaft (B, 3), on_ray (B,) bool): where no two directions fix the
    shaft point but some view sees it and the tip is fixed (``on_ray``), the point of its ray
    through the finest view that sees it (a crop comes after its full view) at ``shaft_mm`` from
    the tip, on the source's side (the shaft runs back out of the patient towards the source; the
    nearest point of the ray if it misses the sphere); elsewhere the triangulation. A pixel's error
    moves the point by that error over the sine of the ray's angle to the shaft, so on the v7 val
    split the detector's frames fix the direction far less well this way than from two sides
    (benchmarks/bench_memory.py)."""
    b, v = vis.shape[:2]
    seen = vis[:, :, SHAFT] > _SEEN
    finest = (seen * torch.arange(1, v + 1, device=vis.device)).argmax(1)  # the last view that sees it
    rows = torch.arange(b, device=vis.device)
    M = P[rows, finest, :, :3]
    pixel = torch.cat([uv[rows, finest, SHAFT].to(P.dtype), torch.ones_like(M[:, :1, 0])], -1)
    ray = _unit(torch.linalg.solve(M, pixel[..., None])[..., 0])  # det M > 0: into the scene
    source = _sources(P[rows, finest])
    rel = source - points[:, TIP]
    near = (rel * ray).sum(-1)
    disc = near**2 - ((rel * rel).sum(-1) - shaft_mm**2)
    on_ray = source + (-near - disc.clamp_min(0.0).sqrt())[:, None] * ray
    use = (strength[:, SHAFT] < _FIXED) & (strength[:, TIP] >= _FIXED) & seen.any(1)
    return torch.where(use[:, None], on_ray, points[:, SHAFT]), use


def cannula_frame(tip: torch.Tensor, shaft: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """(B, 3) each -> (B, 3, 3) whose columns are the cannula's axes: +z from the shaft point to the
    tip, +x as near ``right`` (the LAT beam) as is orthogonal."""
    z = _unit(tip - shaft)
    x = _unit(right - (right * z).sum(-1, keepdim=True) * z)
    return torch.stack([x, torch.linalg.cross(z, x), z], dim=-1)


def weights(residual: torch.Tensor, strength: torch.Tensor) -> torch.Tensor:
    """How much one frame's triangulation of a landmark counts in an average over frames: its
    strength (0 when no two directions fix it) over 1 + its reprojection residual squared (px)."""
    return strength.clamp_min(0.0) / (1.0 + residual**2)


def _describe(pts, residual, strength, P, lat: int, shaft_mm: float, directions: bool) -> torch.Tensor:
    """The features (module docstring) of triangulated landmarks ``pts`` (B, K, 3)."""
    tip, shaft, entry, target = (pts[:, k] for k in (TIP, SHAFT, ENTRY, TARGET))
    rot = cannula_frame(tip, shaft, P[:, lat, 2, :3])

    def local(v: torch.Tensor) -> torch.Tensor:
        return (rot.transpose(-1, -2) @ v[..., None])[..., 0]

    axis = local(_unit(target - entry))
    e_z = torch.zeros_like(axis)
    e_z[:, 2] = 1.0
    to_entry = local(entry - tip)
    turn = torch.linalg.cross(e_z, axis)  # sin(angle) x the turn's axis, in the cannula's frame
    out = [
        to_entry / _CM,
        local(target - tip) / _CM,
        axis,
        turn,
        axis[:, 2:3],  # cos(angle)
        (entry - tip).norm(dim=-1, keepdim=True) / _CM,
        (tip - shaft).norm(dim=-1, keepdim=True) / shaft_mm,
        residual / 10.0,
        strength,
    ]
    if directions:  # the directions of the expert's navigation step and of its turn
        out += [_unit(to_entry), _unit(turn)]
    return torch.cat(out, dim=-1)


def _read(uv: torch.Tensor, vis: torch.Tensor, P: torch.Tensor, shaft_mm: float, shaft_ray: bool):
    """``landmarks``, with the shaft point put on its ray where one direction sees it (``shaft_ray``)."""
    P, pts, residual, strength = landmarks(uv, vis, P)
    if shaft_ray:
        pts = pts.clone()
        pts[:, SHAFT] = shaft_on_ray(uv, vis, P, pts, strength, shaft_mm)[0]
    return P, pts, residual, strength


def features(
    uv: torch.Tensor,
    vis: torch.Tensor,
    P: torch.Tensor,
    lat: int,
    shaft_mm: float,
    memory: torch.Tensor | None = None,
    directions: bool = False,
    shaft_ray: bool = False,
    frames: bool = False,
):
    """uv (B, V, K, 2) detected pixels, vis (B, V, K), P (B, V, 3, 4) the views' matrices (as the
    images were shifted), ``lat`` the index of a LAT view -> (B, 23) float32 (module docstring;
    (B, 29) with ``directions``).

    ``memory`` (B, 2, 3): the entry and the target averaged over the episode's frames so far
    (``policies.act.memory``, in the scan's frame); then twice as many: the same features again with
    those in place of this frame's entry and target (the tip and the frame stay this frame's).
    ``shaft_ray``: a shaft point seen along one direction only placed on its ray (``shaft_on_ray``).
    ``frames``: also return ``action_frames``' (B, 2, 3, 3) from the same triangulation, as a pair."""
    P, pts, residual, strength = _read(uv, vis, P, shaft_mm, shaft_ray)
    out = [_describe(pts, residual, strength, P, lat, shaft_mm, directions)]
    if memory is not None:
        held = pts.clone()
        held[:, ENTRY], held[:, TARGET] = memory[:, 0].to(pts.dtype), memory[:, 1].to(pts.dtype)
        out.append(_describe(held, residual, strength, P, lat, shaft_mm, directions))
    feats = torch.cat(out, dim=-1).to(torch.float32)
    return (feats, _frames(pts, P, lat, memory)) if frames else feats


def _basis(first: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """(B, 3) each, ``ref`` unit -> (B, 3, 3) orthonormal right-handed columns: ``first`` made unit
    (+x where it is about zero), then ``ref`` less its part along it (+x or +y where the two are
    about parallel), then their cross product."""
    e = torch.eye(3, dtype=first.dtype, device=first.device)
    n = first.norm(dim=-1, keepdim=True)
    a = torch.where(n > 1e-9, first / n.clamp_min(1e-12), e[0].expand_as(first))
    b = ref - (ref * a).sum(-1, keepdim=True) * a
    alt = torch.where((a[:, :1]).abs() > 0.9, e[1].expand_as(a), e[0].expand_as(a))
    b_alt = alt - (alt * a).sum(-1, keepdim=True) * a
    b = _unit(torch.where(b.norm(dim=-1, keepdim=True) > 0.1, b, b_alt))
    return torch.stack([a, b, torch.linalg.cross(a, b)], dim=-1)


def action_frames(
    uv: torch.Tensor,
    vis: torch.Tensor,
    P: torch.Tensor,
    lat: int,
    shaft_mm: float,
    memory: torch.Tensor | None = None,
    shaft_ray: bool = False,
) -> torch.Tensor:
    """(B, 2, 3, 3) float32, in the cannula's frame (``features``' arguments): the frame whose first
    axis is the unit direction of the step to the entry (then the shaft's axis less its part
    along it), and the frame whose first axis is the turn's axis, the shaft crossed with the
    planned axis (then the shaft's axis itself); from ``memory``'s entry and target when given.

    What the recipe's head reads ACT's translations and turns in: the expert's
    navigation step points along the first axis of the one and its turn about the first axis of
    the other, so a network that predicts them in these frames predicts a length along a given
    direction. In the cannula's own frame it must find the direction from the token as well, and
    L1 regression of the three components shrinks the length as the direction gets uncertain:
    runs/dagger-m40/round-1 turned 0.60 deg a step on val expert orientation steps where the
    label turns 0.93, and switched to inserting about on schedule, so it went in about 5 deg short."""
    P, pts, _, _ = _read(uv, vis, P, shaft_mm, shaft_ray)
    return _frames(pts, P, lat, memory)


def _frames(pts: torch.Tensor, P: torch.Tensor, lat: int, memory: torch.Tensor | None) -> torch.Tensor:
    """``action_frames`` of triangulated landmarks ``pts`` (B, K, 3) through normalised ``P``."""
    tip, shaft = pts[:, TIP], pts[:, SHAFT]
    entry, target = (pts[:, ENTRY], pts[:, TARGET]) if memory is None else (memory[:, 0], memory[:, 1])
    entry, target = entry.to(pts.dtype), target.to(pts.dtype)
    rot = cannula_frame(tip, shaft, P[:, lat, 2, :3]).transpose(-1, -2)
    to_entry = (rot @ (entry - tip)[..., None])[..., 0]
    axis = (rot @ _unit(target - entry)[..., None])[..., 0]
    e_z = torch.zeros_like(axis)
    e_z[:, 2] = 1.0
    turn = torch.linalg.cross(e_z, axis)
    return torch.stack([_basis(to_entry, e_z), _basis(turn, e_z)], dim=1).to(torch.float32)
