"""Vertebra masks for a CT that has none (``xspine-data segment``): an active shape model walk.

From one anchored vertebra (a mask of it, or a point in its body), each level's shape model (the
pipeline's, ``stages.ssm``) is fitted to the CT's bone and the walk goes on to the next level up
and down the column, one level at a time, until the requested levels or the volume end. Per level:

1. **Start**: the neighbour's fitted pose moved along its superior axis by half of both bodies'
   heights plus the disc between (``anatomy.morphometry``), tried at a few sagittal tilts and
   heights; for the anchor, its mask's mesh fitted as the import fits (``geometry.ssm.fit_ssm``,
   the image's edge cut off as for any truncated vertebra) or the point as the body's centre.
2. **Global fit** to the bone's outer surface (the smoothed CT over ``bone_hu`` with each axial
   slice's holes filled, so marrow makes no inner edge): trimmed closest points, pose by Kabsch,
   shape coefficients by ridge least squares within +-3 sd, as ``fit_ssm`` does; only model-to-bone
   pairs, since the bone also holds the neighbours, the rib heads and contrast-filled vessels.
3. **Profile search** (an active shape model: Cootes et al. 1995): along each vertex's normal,
   within ``reach_mm``, the nearest crossing of ``boundary_hu`` from bone to soft tissue (the
   polarity a neighbour's facing endplate does not have); the pose and coefficients are re-solved
   on those points, then a free-form step lets the surface follow them (displacements smoothed
   over ``smooth_sigma_mm`` of the surface, at most ``max_free_mm`` from the model), for what the
   phantom-built shape space cannot express.
4. **Gates**: a level is left out, with one line naming why, when its fit error (RMS distance
   along the normals from its surface to the bone's boundary, over the closest ``fit_share`` of
   the vertices) is over ``max_rmse_mm``,
   when its mask overlaps an already fitted neighbour by more than ``max_overlap`` of its volume
   (the fit slid onto it), or when less than ``min_seen`` of it lies in the volume (its end).
   Beyond a level left out the walk goes on from where that level was expected.
5. **Masks**: each fitted surface, voxelised on the CT's grid (voxel centres inside, slice by
   slice), written as TotalSegmentator's v2 multilabel file with its label table
   (``anatomy.totalseg.write_multilabel``); an anchor given as a mask is written as given.
6. **Refinement** (``refine``): near its fitted surface each mask follows the CT's bone voxel by
   voxel (over ``refine_hu``), deep inside it keeps the marrow, and its holes are filled.

Hand-written because no maintained library fits statistical shape models to CT bone; the pieces
(k-d trees, trilinear sampling, Kabsch, sparse smoothing) are scipy's and numpy's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy import ndimage, sparse
from scipy.spatial import cKDTree

from .anatomy import totalseg
from .anatomy.levels import PROCEDURE_LEVELS, STORE_IDS
from .anatomy.morphometry import disc_height_mm, morphometry
from .errors import ConfigError, InputError
from .geometry.mesh import mask_to_mesh
from .geometry.ssm import FieldOfView, ShapeModel, apply, fit_ssm, kabsch


@dataclass(frozen=True)
class SegmentParams:
    """How ``segment`` fits (see the module docstring for each step)."""

    bone_hu: float = 250.0
    boundary_hu: float = 200.0
    ct_smooth_mm: float = 0.5
    global_iterations: int = 30
    profile_iterations: int = 10
    free_iterations: int = 6
    reach_mm: float = 3.0
    smooth_sigma_mm: float = 1.2
    max_free_mm: float = 4.0
    fit_share: float = 0.8
    max_rmse_mm: float = 2.0
    max_overlap: float = 0.2
    min_seen: float = 0.25
    refine_hu: float = 130.0
    refine_out_mm: float = 2.0
    refine_in_mm: float = 2.0


@dataclass(frozen=True)
class Anchor:
    """Where the walk starts: ``level`` and either ``point`` (world RAS+ mm, in the body) or ``mask``."""

    level: str
    point: tuple[float, float, float] | None = None
    mask: str | None = None

    @classmethod
    def parse(cls, text: str) -> Anchor:
        """``LEVEL:X,Y,Z`` (world RAS+ mm, as 3D Slicer shows a point) or ``LEVEL:MASK.nii.gz``."""
        level, sep, rest = str(text).partition(":")
        level, rest = level.strip(), rest.strip()
        if not sep or not rest:
            raise ConfigError(
                f"Expected an anchor LEVEL:X,Y,Z or LEVEL:MASK.nii.gz. Got {text!r} instead.", option="anchor"
            )
        if level not in PROCEDURE_LEVELS:
            raise ConfigError(f"Expected an anchor level within T1-L5. Got {level!r} instead.", option="anchor")
        if rest.endswith((".nii", ".nii.gz")):
            return cls(level, mask=rest)
        try:
            xyz = tuple(float(v) for v in rest.split(","))
        except ValueError:
            xyz = ()
        if len(xyz) != 3 or not all(np.isfinite(xyz)):
            raise ConfigError(
                f"Expected the anchor's point as X,Y,Z in mm or a .nii.gz mask. Got {rest!r} instead.", option="anchor"
            )
        return cls(level, point=xyz)


@dataclass
class LevelFit:
    """One level's outcome: the fitted surface (world mm, the model's faces), its fit error, and
    why it was left out ('' when kept); ``past_end``: left out for lying beyond the volume, which
    is no failure."""

    level: str
    vertices: np.ndarray
    faces: np.ndarray
    pose: np.ndarray
    rmse_mm: float
    reason: str = ""
    voxels: int = 0
    past_end: bool = False

    def leave_out_past_end(self, seen: float) -> None:
        self.reason, self.past_end = f"{seen:.0%} of it in the volume (its end)", True


@dataclass
class Segmentation:
    """What ``segment`` found: ``labels`` on the CT's grid (TotalSegmentator v2 ids), per level."""

    labels: np.ndarray
    affine: np.ndarray
    fits: dict[str, LevelFit] = field(default_factory=dict)

    @property
    def kept(self) -> list[str]:
        return [lv for lv in PROCEDURE_LEVELS if lv in self.fits and not self.fits[lv].reason]

    @property
    def left_out(self) -> dict[str, str]:
        return {lv: f.reason for lv, f in self.fits.items() if f.reason}


class _Bone:
    """The CT prepared for fitting: smoothed HU (trilinear samples) and the bone's outer surface."""

    def __init__(self, ct: totalseg.Volume, params: SegmentParams):
        self.affine = np.asarray(ct.affine, np.float64)
        self.inverse = np.linalg.inv(self.affine)
        self.shape = ct.data.shape
        spacing = np.sqrt((self.affine[:3, :3] ** 2).sum(axis=0))
        self.hu = ndimage.gaussian_filter(ct.data.astype(np.float32), params.ct_smooth_mm / spacing)
        bone = self.hu > params.bone_hu
        for k in range(bone.shape[2]):  # marrow under the threshold would make an inner surface
            bone[:, :, k] = ndimage.binary_fill_holes(bone[:, :, k])
        edge = bone & ~ndimage.binary_erosion(bone)
        self.points = self.to_world(np.argwhere(edge).astype(np.float64))
        if len(self.points) < 100:
            raise InputError(f"no bone over {params.bone_hu:g} HU in the CT", file=ct.path)
        self.tree = cKDTree(self.points)
        self.seen = FieldOfView(self.affine, tuple(self.shape))

    def to_world(self, ijk: np.ndarray) -> np.ndarray:
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def to_index(self, world: np.ndarray) -> np.ndarray:
        return world @ self.inverse[:3, :3].T + self.inverse[:3, 3]

    def sample(self, world: np.ndarray) -> np.ndarray:
        return ndimage.map_coordinates(self.hu, self.to_index(world).T, order=1, mode="nearest")


class _Fitter:
    """One level's shape model against the bone."""

    def __init__(self, model: ShapeModel, bone: _Bone, params: SegmentParams):
        self.model, self.bone, self.p = model, bone, params
        self.n, self.k = model.n_vertices, len(model.stdev)
        self.basis = model.modes[:, : self.n] * model.stdev[:, None, None]

    def surface(self, pose: np.ndarray, coeffs: np.ndarray) -> np.ndarray:
        return apply(pose, self.model.mean + np.tensordot(coeffs, self.basis, axes=1))

    def solve(self, coeffs, idx, target, shape_too: bool = True):
        """Pose (and coefficients) that bring model vertices ``idx`` onto ``target`` (world)."""
        shape = self.model.mean + np.tensordot(coeffs, self.basis, axes=1)
        pose = kabsch(shape[idx], target)
        if shape_too and self.k:
            local = (target - pose[:3, 3]) @ pose[:3, :3]
            a = self.basis[:, idx].reshape(self.k, -1).T
            r = (local - self.model.mean[idx]).ravel()
            w = len(idx) / self.n  # the prior weighs like one observation per model vertex
            coeffs = np.clip(np.linalg.solve(a.T @ a + w * np.eye(self.k), a.T @ r), -3.0, 3.0)
        return pose, coeffs

    def global_fit(self, pose, coeffs, shape_too: bool = True):
        for _ in range(self.p.global_iterations):
            world = self.surface(pose, coeffs)
            d, j = self.bone.tree.query(world)
            keep = np.nonzero(d <= min(max(2.5 * np.median(d), 1.0), 8.0))[0]
            if len(keep) < 10:
                break
            pose, coeffs = self.solve(coeffs, keep, self.bone.points[j[keep]], shape_too)
        return pose, coeffs

    def error(self, world: np.ndarray) -> float:
        """RMS distance along the normals to the bone's boundary, over the closest ``fit_share`` of
        the scanned vertices (one without a boundary within ``reach_mm`` counts as that far).
        Interpolated, so it does not grow with the voxel size as distances to voxel centres do."""
        disp, found, _ = self.profile(world)
        scanned = self.bone.seen.inside(world)
        d = np.where(found, np.abs(disp), self.p.reach_mm)[scanned]
        if len(d) == 0:
            return np.inf
        d = np.sort(d)[: max(1, int(self.p.fit_share * len(d)))]
        return float(np.sqrt(np.mean(d**2)))

    def profile(self, world: np.ndarray):
        """Signed offset along each vertex normal to the nearest outward ``boundary_hu`` crossing."""
        normals = trimesh.Trimesh(world, self.model.faces, process=False).vertex_normals
        offs = np.arange(-self.p.reach_mm, self.p.reach_mm + 1e-9, 0.5)
        vals = np.stack([self.bone.sample(world + o * normals) for o in offs], axis=1)
        t = self.p.boundary_hu
        cross = (vals[:, :-1] >= t) & (vals[:, 1:] < t)
        pos = offs[:-1] + 0.5 * (vals[:, :-1] - t) / np.maximum(vals[:, :-1] - vals[:, 1:], 1e-6)
        dist = np.where(cross, np.abs(pos), np.inf)
        j = np.argmin(dist, axis=1)
        rows = np.arange(len(world))
        found = np.isfinite(dist[rows, j]) & self.bone.seen.inside(world)
        return np.where(found, pos[rows, j], 0.0), found, normals

    def support(self, world: np.ndarray) -> float:
        """Share of the vertices with a bone-to-soft-tissue crossing within 1.5 mm along their
        normal: a fit astride a disc or on a rib has the wrong polarity where it is wrong."""
        disp, found, _ = self.profile(world)
        return float(np.mean(found & (np.abs(disp) <= 1.5)))

    def asm(self, pose, coeffs):
        for _ in range(self.p.profile_iterations):
            world = self.surface(pose, coeffs)
            disp, found, normals = self.profile(world)
            idx = np.nonzero(found)[0]
            if len(idx) < 10:
                break
            pose, coeffs = self.solve(coeffs, idx, world[idx] + disp[idx, None] * normals[idx])
        return pose, coeffs

    def free_form(self, world0: np.ndarray) -> np.ndarray:
        """The fitted model's surface let follow the profiles, smoothly, at most ``max_free_mm`` away."""
        if self.p.free_iterations <= 0:
            return world0
        s = self.p.smooth_sigma_mm
        d = cKDTree(world0).sparse_distance_matrix(cKDTree(world0), 2.5 * s, output_type="coo_matrix")
        w = sparse.csr_matrix((np.exp(-0.5 * (d.data / s) ** 2), (d.row, d.col)), shape=(self.n, self.n))
        w = w + sparse.identity(self.n, format="csr")  # the diagonal (distance 0) is not stored
        cur = world0.copy()
        for _ in range(self.p.free_iterations):
            disp, found, normals = self.profile(cur)
            weight = found.astype(np.float64)
            num, den = w @ (weight * disp), w @ weight
            step = np.where(den > 0.5, num / np.maximum(den, 1e-9), 0.0)
            cur = cur + step[:, None] * normals
            off = cur - world0
            length = np.linalg.norm(off, axis=1)
            cur = world0 + off * (np.minimum(length, self.p.max_free_mm) / np.maximum(length, 1e-9))[:, None]
        return cur


def _tilt(pose: np.ndarray, deg: float, dz: float) -> np.ndarray:
    """``pose`` turned by ``deg`` about its own x axis and moved ``dz`` mm along its own z."""
    a = np.deg2rad(deg)
    m = np.eye(4)
    m[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    m[2, 3] = dz
    return pose @ m


def _shift(pose: np.ndarray, xyz) -> np.ndarray:
    out = pose.copy()
    out[:3, 3] += np.asarray(xyz, np.float64)
    return out


def _about_centroid(pose: np.ndarray, model: ShapeModel, deg: float) -> np.ndarray:
    """``pose`` turned by ``deg`` about the model's x axis through its mean's centroid."""
    c = model.mean.mean(axis=0)
    to, back = np.eye(4), np.eye(4)
    to[:3, 3], back[:3, 3] = -c, c
    return pose @ back @ _tilt(np.eye(4), deg, 0.0) @ to


def step_mm(lower: str, upper: str) -> float:
    """Centre-to-centre distance of two neighbouring vertebrae: half of both bodies and the disc."""
    return (morphometry(lower).body_height + morphometry(upper).body_height) / 2 + disc_height_mm(upper)


def _fit_level(
    fitter: _Fitter, starts: list[np.ndarray], expected: np.ndarray, reach_mm: float
) -> tuple[np.ndarray, np.ndarray, float, str]:
    """The best of the rigid-then-shape global fits from ``starts`` whose body centre stays within
    ``reach_mm`` of ``expected`` (a fit that drifts farther has slid onto a neighbour or a rib),
    then the profile search. Returns the pose, the surface, its fit error and why it cannot be
    kept ('' when it can)."""
    best = None
    zero = np.zeros(fitter.k)
    for start in starts:
        pose, _ = fitter.global_fit(start, zero, shape_too=False)
        pose, coeffs = fitter.global_fit(pose, zero)
        score = fitter.support(fitter.surface(pose, coeffs))
        if np.linalg.norm(pose[:3, 3] - expected) > reach_mm:
            score = -1.0
        if best is None or score > best[2]:
            best = (pose, coeffs, score)
    pose, coeffs, score = best
    if score < 0:
        why = f"every fit slid more than {reach_mm:.0f} mm from where it was expected (onto a neighbour?)"
        return pose, fitter.surface(pose, coeffs), np.inf, why
    pose, coeffs = fitter.asm(pose, coeffs)
    world = fitter.free_form(fitter.surface(pose, coeffs))
    return pose, world, fitter.error(world), ""


def _anchor_mask(anchor: Anchor, ct: totalseg.Volume, bone: _Bone) -> np.ndarray:
    vol = totalseg.load_volume(anchor.mask, f"anchor {anchor.level}", integer=True)
    totalseg.check_same_grid(ct, vol, f"anchor {anchor.level}")
    data = np.asarray(vol.data)
    own = data == STORE_IDS[anchor.level]  # a multilabel file: the level's v2 id; else any label
    mask = own if own.any() else data > 0
    if not mask.any():
        raise InputError(f"the anchor mask of {anchor.level} is empty", file=anchor.mask)
    return mask


def segment(
    ct: totalseg.Volume,
    anchor: Anchor,
    models: dict[str, ShapeModel],
    levels: tuple[str, ...] = PROCEDURE_LEVELS,
    params: SegmentParams = SegmentParams(),
) -> Segmentation:
    """Masks of ``levels`` in ``ct`` from ``anchor`` (its level among them), one model per level."""
    levels = tuple(levels)
    if anchor.level not in levels:
        raise ConfigError(f"Expected the anchor's level {anchor.level} among the levels {levels}.", option="anchor")
    missing = [lv for lv in levels if lv not in models]
    if missing:
        raise ConfigError(f"Expected a shape model for every level. Got none for {missing}.", option="levels")
    bone = _Bone(ct, params)
    labels = np.zeros(ct.data.shape, np.uint8)
    out = Segmentation(labels, bone.affine)
    given = None
    fitter = _Fitter(models[anchor.level], bone, params)
    if anchor.mask is not None:
        given = _anchor_mask(anchor, ct, bone)
        mesh = mask_to_mesh(given, bone.affine)
        fit = fit_ssm(models[anchor.level], mesh.vertices, mesh.faces, seen=bone.seen)
        starts = [fit.pose]
        expected = fit.pose[:3, 3]
    else:
        point = np.asarray(anchor.point, np.float64)
        if not bone.seen.inside(point[None])[0]:
            lo, hi = bone.to_world(np.zeros(3)), bone.to_world(np.array(bone.shape, float) - 1)
            raise InputError(
                f"the anchor point of {anchor.level} {_mm(point)} mm lies outside the CT "
                f"(from {_mm(np.minimum(lo, hi))} to {_mm(np.maximum(lo, hi))} mm)",
                file=ct.path,
            )
        if bone.tree.query(point)[0] > 20.0:
            raise InputError(f"no bone within 20 mm of the anchor point of {anchor.level}", file=ct.path)
        centre = np.eye(4)  # the model's axes are the patient's (RAS); its centroid on the point
        centre[:3, 3] = point - models[anchor.level].mean.mean(axis=0)
        expected = centre[:3, 3]
        starts = [
            _about_centroid(_shift(centre, (0.0, y, z)), models[anchor.level], a)
            for a in (-20.0, 0.0, 20.0)
            for y in (-6.0, 0.0, 6.0)
            for z in (-6.0, 0.0, 6.0)
        ]
    pose, world, err, why = _fit_level(fitter, starts, expected, 15.0)
    if why and given is None:
        raise InputError(f"the anchor {anchor.level} could not be fitted: {why}", file=ct.path)
    _keep(out, anchor.level, pose, world, fitter, err, params, given)
    i0 = levels.index(anchor.level)
    for direction in (-1, 1):  # towards the head (T1 is index 0), then towards the feet
        prev, prev_pose, before = anchor.level, out.fits[anchor.level].pose, None
        for i in range(i0 + direction, len(levels) if direction > 0 else -1, direction):
            lv = levels[i]
            upper, lower = (lv, prev) if direction < 0 else (prev, lv)
            dz = step_mm(lower, upper) * (1 if direction < 0 else -1)  # the model's z is superior
            guess = _tilt(prev_pose, 0.0, dz)
            if before is not None:  # along the column as the last two levels run, not the last's own axis
                run = prev_pose[:3, 3] - before[:3, 3]
                guess[:3, 3] = prev_pose[:3, 3] + run / np.linalg.norm(run) * abs(dz)
            fitter = _Fitter(models[lv], bone, params)
            seen = bone.seen.inside(fitter.surface(guess, np.zeros(fitter.k))).mean()
            if seen < params.min_seen:
                out.fits[lv] = LevelFit(lv, np.zeros((0, 3)), models[lv].faces, guess, np.inf)
                out.fits[lv].leave_out_past_end(seen)
                break
            starts = [_tilt(guess, a, z) for a in (-8.0, 0.0, 8.0) for z in (-3.0, 0.0, 3.0)]
            pose, world, err, why = _fit_level(fitter, starts, guess[:3, 3], 0.45 * abs(dz))
            _keep(out, lv, pose, world, fitter, err, params, None, why)
            before, prev = prev_pose, lv
            prev_pose = pose if not out.fits[lv].reason else guess
    refine(out, ct.data, params, fixed=anchor.level if given is not None else None)
    return out


_IN_SLICE = np.zeros((3, 3, 3), bool)  # 4-connected within an axial slice (k), none across
_IN_SLICE[:, :, 1] = ndimage.generate_binary_structure(2, 1)


def refine(out: Segmentation, hu: np.ndarray, params: SegmentParams, fixed: str | None = None) -> None:
    """Let each kept level's voxelised fit follow the CT's bone, voxel by voxel (the last step).

    Within ``refine_out_mm`` of its fitted surface, inside or out (at least one voxel along the
    grid's coarsest axis), a voxel is the level's when its HU is over ``refine_hu``; deeper inside
    than ``refine_in_mm`` it is the level's whatever its HU (marrow); holes are filled. A voxel near
    two levels goes to the one it lies deepest in (signed distance). The shape model cannot follow
    a real vertebra's processes and cortex to the voxel; the threshold can, but only near the fit,
    which keeps the ribs, discs and vessels out. ``fixed`` (an anchor given as a mask) stays as given."""
    spacing = np.sqrt((out.affine[:3, :3] ** 2).sum(axis=0))
    reach = max(params.refine_out_mm, float(spacing.max()))
    pad = np.ceil(reach / spacing).astype(int) + 1
    ids = {STORE_IDS[lv]: lv for lv in out.kept if lv != fixed}
    depth = np.full(out.labels.shape, np.inf, np.float32)  # signed mm to the nearest fitted surface
    owner = np.zeros(out.labels.shape, np.uint8)
    boxes, found = {}, ndimage.find_objects(out.labels)  # each label's bounding box, in one pass
    for k in ids:
        if k > len(found) or found[k - 1] is None:  # every voxel already a neighbour's: nothing to refine
            continue
        box = boxes[k] = tuple(
            slice(max(b.start - q, 0), min(b.stop + q, n)) for b, q, n in zip(found[k - 1], pad, out.labels.shape)
        )
        mask = out.labels[box] == k
        signed = np.where(
            mask,
            -ndimage.distance_transform_edt(mask, sampling=spacing),
            ndimage.distance_transform_edt(~mask, sampling=spacing),
        ).astype(np.float32)
        d, o = depth[box], owner[box]
        nearer = signed < d
        d[nearer], o[nearer] = signed[nearer], k
    bone = ((depth <= reach) & (hu > params.refine_hu)) | (depth < -params.refine_in_mm)
    for k, box in boxes.items():
        lab = out.labels[box]
        own = owner[box] == k
        mine = ndimage.binary_fill_holes(bone[box] & own)
        inside = own & (depth[box] < 0)  # marrow that reaches a disc through a thin endplate: filled slice by slice
        mine |= inside & ndimage.binary_fill_holes(mine, structure=_IN_SLICE)
        lab[(lab == k) & ~mine] = 0
        lab[mine & (lab == 0)] = k
        out.fits[ids[k]].voxels = int(np.count_nonzero(lab == k))  # all of the level lies in its box


def _keep(out: Segmentation, level: str, pose, world, fitter: _Fitter, err: float, params, given, why="") -> None:
    """Voxelise the level, apply the gates and write it into ``out.labels`` unless one fails."""
    fit = LevelFit(level, world, fitter.model.faces, pose, err, why)
    out.fits[level] = fit
    if why:
        return
    mask = given if given is not None else voxelise(fitter.bone.to_index(world), fitter.model.faces, out.labels.shape)
    if given is None:
        if err > params.max_rmse_mm:
            fit.reason = f"fit error {err:.2f} mm over {params.max_rmse_mm:g} mm (unlike the level's model)"
        seen = fitter.bone.seen.inside(world).mean()
        if not fit.reason and seen < params.min_seen:
            fit.leave_out_past_end(seen)
        taken = out.labels[mask]
        if not fit.reason and mask.any() and np.count_nonzero(taken) > params.max_overlap * mask.sum():
            other = _level_of(int(np.bincount(taken[taken > 0]).argmax()))
            share = np.count_nonzero(taken) / mask.sum()
            fit.reason = f"overlaps {other} by {share:.0%} of its volume (the fit slid onto it)"
        if not mask.any() and not fit.reason:
            fit.reason = "its fitted surface holds no voxel centre"
    if fit.reason:
        return
    free = mask & (out.labels == 0)  # a voxel already given to a neighbour stays with it
    out.labels[free] = STORE_IDS[level]
    fit.voxels = int(free.sum())


def _mm(v) -> str:
    return "(" + ", ".join(f"{float(x):.1f}" for x in v) + ")"


def _level_of(label: int) -> str:
    return next(lv for lv, k in STORE_IDS.items() if k == label)


def voxelise(vertices_ijk: np.ndarray, faces: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Voxel centres inside a closed mesh given in voxel index coordinates: per slice ``k``, the
    mesh's cross-section, filled along each row ``i`` by the even-odd rule."""
    mesh = trimesh.Trimesh(vertices_ijk, faces, process=False)
    out = np.zeros(shape, bool)
    if len(vertices_ijk) == 0:
        return out
    lo = np.maximum(np.ceil(vertices_ijk.min(axis=0)).astype(int), 0)
    hi = np.minimum(np.floor(vertices_ijk.max(axis=0)).astype(int), np.array(shape) - 1)
    for k in range(lo[2], hi[2] + 1):
        # a hair off the voxel plane: a vertex exactly on it would count its crossing twice
        seg = trimesh.intersections.mesh_plane(mesh, [0.0, 0.0, 1.0], [0.0, 0.0, k + 1e-7])
        if len(seg) == 0:
            continue
        a, b = seg[:, 0, :2], seg[:, 1, :2]
        i_lo, i_hi = np.minimum(a[:, 0], b[:, 0]), np.maximum(a[:, 0], b[:, 0])
        for i in range(max(lo[0], int(np.ceil(i_lo.min()))), min(hi[0], int(np.floor(i_hi.max()))) + 1):
            m = (i_lo <= i) & (i_hi > i)
            if not m.any():
                continue
            t = (i - a[m, 0]) / (b[m, 0] - a[m, 0])
            j = np.sort(a[m, 1] + t * (b[m, 1] - a[m, 1]))
            for start, end in zip(j[0::2], j[1::2]):
                j0, j1 = max(int(np.ceil(start)), 0), min(int(np.floor(end)), shape[1] - 1)
                if j1 >= j0:
                    out[i, j0 : j1 + 1, k] = True
    return out
