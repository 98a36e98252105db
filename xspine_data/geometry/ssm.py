"""Statistical shape models of one vertebral level, with reference trajectories.

Build (``build_ssm``): a template (the first atlas member, decimated) is
registered to every member, rigidly (ICP) then non-rigidly (Amberg et al.
2007 optimal-step non-rigid ICP, ``trimesh.registration.nricp_amberg``), which
puts all members in vertex correspondence. Generalised Procrustes analysis
(rigid, no scale: size is shape here, in mm) aligns them; PCA keeps the modes
that explain a configured share of the variance.

The annotated trajectory points (entry and target per side) ride along as
extra landmarks in every shape vector, so each mode moves the surface and the
trajectories together: fitting the surface of a new vertebra predicts where
its trajectories lie ("augmented" point distribution model).

Fit (``fit_ssm``): pose (rigid) and shape coefficients are found by
alternating closest-point correspondence (both directions, trimmed), Kabsch
and a ridge-regularised least-squares solve for the coefficients (prior:
the PCA variances). A residual step then moves each landmark by the
Gaussian-weighted residual displacement of the model vertices near it, so
what the modes cannot express is carried over locally too.

Frames: the model lives in the frame of the template member (for the phantom
atlas: the vertebra's own frame, x right, y anterior, z superior, mm). A fit
returns the pose that maps model coordinates to the subject's world RAS+ mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..errors import XspineError

#: Landmark order in every shape vector: per side, entry then target.
LANDMARKS = ("left_entry", "left_target", "right_entry", "right_target")


@dataclass(frozen=True)
class FieldOfView:
    """The scanned box of a subject's image: voxel index -> world ``affine`` (4, 4), ``shape`` (3,).

    A vertebra cut by the image's edge has a mesh with a flat cap there and nothing beyond it. A
    fit compares the model with the subject only where both can exist: ``inside`` is True for
    points at least ``margin_vox`` voxels within the image (the cap lies on its last voxel centres,
    blurred by the mask's smoothing)."""

    affine: np.ndarray
    shape: tuple[int, int, int]
    margin_vox: float = 1.0

    @cached_property
    def _inverse(self) -> np.ndarray:
        return np.linalg.inv(np.asarray(self.affine, np.float64))

    def inside(self, points: np.ndarray) -> np.ndarray:
        inv = self._inverse
        ijk = points @ inv[:3, :3].T + inv[:3, 3]
        m = self.margin_vox
        return np.all((ijk >= m) & (ijk <= np.asarray(self.shape) - 1 - m), axis=1)


@dataclass
class AtlasShape:
    """One atlas member of a level.

    vertices : (N, 3) float64 mm, any rigid frame (the member's own).
    faces : (M, 3) int, outward.
    landmarks : (4, 3) float64 mm in the same frame, in ``LANDMARKS`` order.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    landmarks: np.ndarray


@dataclass
class ShapeModel:
    """An augmented point distribution model of one level.

    mean : (N, 3) float64 mm, model frame; faces : (F, 3) int32 (template topology).
    mean_landmarks : (4, 3) float64 mm, in ``LANDMARKS`` order.
    modes : (K, N + 4, 3) float64, orthonormal over the stacked vertex and
        landmark coordinates; stdev : (K,) mm along each mode.
    registration_rmse : (n,) mm, template-to-member surface RMSE per member.
    """

    level: str
    mean: np.ndarray
    faces: np.ndarray
    mean_landmarks: np.ndarray
    modes: np.ndarray
    stdev: np.ndarray
    members: list[str]
    registration_rmse: np.ndarray

    @property
    def n_vertices(self) -> int:
        return len(self.mean)

    def instance(self, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (N, 3) and landmarks (4, 3) of the shape at ``coeffs`` (K,), in stdev units."""
        flat = np.concatenate([self.mean, self.mean_landmarks]) + np.tensordot(coeffs * self.stdev, self.modes, axes=1)
        return flat[: self.n_vertices], flat[self.n_vertices :]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "mean": self.mean,
            "faces": self.faces.astype(np.int32),
            "mean_landmarks": self.mean_landmarks,
            "modes": self.modes,
            "stdev": self.stdev,
            "registration_rmse": self.registration_rmse,
        }

    @classmethod
    def from_arrays(cls, level: str, members: list[str], a: dict) -> ShapeModel:
        return cls(
            level, a["mean"], a["faces"], a["mean_landmarks"], a["modes"], a["stdev"], members, a["registration_rmse"]
        )


@dataclass
class SsmFit:
    """The model fitted to one subject vertebra.

    pose : (4, 4) float64, model frame -> world RAS+ mm.
    coeffs : (K,) shape coefficients in stdev units.
    vertices : (N, 3) world mm, the fitted surface (template topology).
    landmarks : (4, 3) world mm, propagated trajectory points (``LANDMARKS`` order).
    rmse_mm : symmetric surface distance RMSE between fit and subject mesh.
    """

    pose: np.ndarray
    coeffs: np.ndarray
    vertices: np.ndarray
    landmarks: np.ndarray
    rmse_mm: float


def decimate(vertices: np.ndarray, faces: np.ndarray, n_vertices: int) -> trimesh.Trimesh:
    """Quadric decimation (fast-simplification) to about ``n_vertices``; keeps the largest piece."""
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    if len(mesh.vertices) > n_vertices:
        mesh = mesh.simplify_quadric_decimation(face_count=2 * n_vertices)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda m: len(m.vertices))
    return mesh


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rigid 4x4 (rotation, no reflection, no scale) that best maps src (n, 3) onto dst (n, 3)."""
    w = np.ones(len(src)) if weights is None else weights
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    h = (src - cs).T @ ((dst - cd) * w[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, cd - r @ cs
    return out


def apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


def rigid_icp(
    src: np.ndarray, dst: np.ndarray, init: np.ndarray, iterations: int = 40, trim: float = 3.0
) -> tuple[np.ndarray, float]:
    """Point-to-point ICP of src (n, 3) onto dst (m, 3) from pose ``init``; both-way, trimmed.

    Returns the pose and its RMS closest-point distance (mm)."""
    tree_d = cKDTree(dst)
    pose = init.copy()
    rms = np.inf
    for _ in range(iterations):
        cur = apply(pose, src)
        d1, j1 = tree_d.query(cur)
        d2, j2 = cKDTree(cur).query(dst[:: max(1, len(dst) // len(src))])
        a = np.concatenate([src, src[j2]])
        b = np.concatenate([dst[j1], dst[:: max(1, len(dst) // len(src))]])
        dist = np.concatenate([d1, d2])
        keep = dist <= trim * max(np.median(dist), 1e-6)
        step = kabsch(apply(pose, a[keep]), b[keep])
        pose = step @ pose
        new = float(np.sqrt(np.mean(dist[keep] ** 2)))
        if abs(rms - new) < 1e-4:
            rms = new
            break
        rms = new
    return pose, rms


def _start_poses(src: np.ndarray, dst: np.ndarray, tilts_deg=(-20.0, 0.0, 20.0)) -> list[np.ndarray]:
    """Initial poses: centroids matched, the model frame tilted about the x axis.

    The model and the subject share anatomical axes up to the spine's
    curvature (RAS+ world, model x right / y anterior / z superior), so a few
    sagittal tilts cover kyphosis and lordosis without a global search."""
    out = []
    for a in np.deg2rad(tilts_deg):
        m = np.eye(4)
        c, s = np.cos(a), np.sin(a)
        m[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
        m[:3, 3] = dst.mean(axis=0) - m[:3, :3] @ src.mean(axis=0)
        out.append(m)
    return out


def surface_rmse(
    a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 2000, seed: int = 0, seen: FieldOfView | None = None
) -> float:
    """Symmetric RMS surface distance (mm), exact point-to-triangle, on ``n`` points of each.

    seen : where the subject ``b`` was scanned; points of ``a`` outside it and points of ``b`` on
        its cut face are left out (neither side has a counterpart there)."""
    rng = np.random.default_rng(seed)
    pa = a.vertices[rng.choice(len(a.vertices), min(n, len(a.vertices)), replace=False)]
    pb = b.vertices[rng.choice(len(b.vertices), min(n, len(b.vertices)), replace=False)]
    if seen is not None:
        pa, pb = pa[seen.inside(pa)], pb[seen.inside(pb)]
    _, da, _ = trimesh.proximity.closest_point(b, pa)
    _, db, _ = trimesh.proximity.closest_point(a, pb)
    return float(np.sqrt(np.mean(np.concatenate([da, db]) ** 2)))


# Optimal-step NICP schedule (ws stiffness, wl landmarks, wn normals, iterations):
# stiff first, then progressively more local, as Amberg et al. recommend.
_NICP_STEPS = [[0.02, 0.0, 0.0, 8], [0.007, 0.0, 0.0, 6], [0.002, 0.0, 0.0, 6]]


def register_template(template: trimesh.Trimesh, member: AtlasShape) -> tuple[np.ndarray, np.ndarray, float]:
    """Template vertices placed on ``member`` (correspondence), rigid pose, and RMSE (mm)."""
    target = trimesh.Trimesh(member.vertices, member.faces, process=False)
    best = min(
        (rigid_icp(template.vertices, target.vertices, p) for p in _start_poses(template.vertices, target.vertices)),
        key=lambda r: r[1],
    )
    pose = best[0]
    moved = template.copy()
    moved.vertices = apply(pose, template.vertices)
    scale = float(np.linalg.norm(np.ptp(target.vertices, axis=0)))
    deformed = trimesh.registration.nricp_amberg(moved, target, steps=_NICP_STEPS, distance_threshold=0.1 * scale)
    deformed = np.asarray(deformed, np.float64)
    rmse = surface_rmse(trimesh.Trimesh(deformed, template.faces, process=False), target)
    return deformed, pose, rmse


def procrustes_align(shapes: np.ndarray, reference: np.ndarray, n_fit: int, iterations: int = 10) -> np.ndarray:
    """Generalised Procrustes (rigid) of shapes (n, P, 3) whose first ``n_fit`` points define the fit.

    The mean's gauge is fixed to ``reference`` (n_fit, 3): the result's mean
    shape is rigidly aligned to it, so the model keeps the template's frame."""
    out = shapes.copy()
    mean = reference
    for _ in range(iterations):
        for i in range(len(out)):
            out[i] = apply(kabsch(out[i, :n_fit], mean), out[i])
        new = out[:, :n_fit].mean(axis=0)
        gauge = kabsch(new, reference)
        out = np.stack([apply(gauge, s) for s in out])
        new = out[:, :n_fit].mean(axis=0)
        if np.sqrt(np.mean((new - mean) ** 2)) < 1e-6:
            break
        mean = new
    return out


def template_size(vertices: np.ndarray, faces: np.ndarray, spacing_mm: float) -> int:
    """Vertices of a mesh of the same area with edges of ``spacing_mm`` (2 triangles per vertex)."""
    area = trimesh.Trimesh(vertices, faces, process=False).area
    return int(area / (2 * np.sqrt(3) / 4 * spacing_mm**2))


def build_ssm(level: str, members: list[AtlasShape], template_spacing_mm: float, variance_kept: float) -> ShapeModel:
    """Build the augmented shape model of ``level`` from its atlas members (>= 2).

    template_spacing_mm : edge length of the decimated template; it sets the
        correspondence density (a fixed vertex count would starve the large
        lumbar vertebrae: thin processes collapse under decimation)."""
    if len(members) < 2:
        raise XspineError(f"SSM {level}: expected at least 2 atlas members. Got {len(members)} instead.")
    first = members[0]
    template = decimate(first.vertices, first.faces, template_size(first.vertices, first.faces, template_spacing_mm))
    shapes, rmse = [], []
    for m in members:
        deformed, pose, err = register_template(template, m)
        back = np.linalg.inv(pose)  # into the template's frame, so the first GPA step starts close
        shapes.append(apply(back, np.concatenate([deformed, m.landmarks])))
        rmse.append(err)
    n = len(template.vertices)
    aligned = procrustes_align(np.stack(shapes), template.vertices, n)
    flat = aligned.reshape(len(members), -1)
    mean = flat.mean(axis=0)
    _, s, vt = np.linalg.svd(flat - mean, full_matrices=False)
    var = s**2 / max(len(members) - 1, 1)
    total = var.sum()
    k = int(np.searchsorted(np.cumsum(var) / total, variance_kept) + 1) if total > 0 else 0
    k = min(k, int(np.sum(var > 1e-12 * max(total, 1e-300))))
    mean = mean.reshape(-1, 3)
    return ShapeModel(
        level=level,
        mean=mean[:n],
        faces=np.asarray(template.faces, np.int32),
        mean_landmarks=mean[n:],
        modes=vt[:k].reshape(k, -1, 3),
        stdev=np.sqrt(var[:k]),
        members=[m.name for m in members],
        registration_rmse=np.asarray(rmse),
    )


def fit_ssm(
    model: ShapeModel,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    regularisation: float = 1.0,
    residual_sigma_mm: float = 4.0,
    max_sd: float = 3.0,
    iterations: int = 30,
    n_points: int = 6000,
    seed: int = 0,
    seen: FieldOfView | None = None,
) -> SsmFit:
    """Fit ``model`` to a subject vertebra (vertices (V, 3) world mm, faces (F, 3)).

    regularisation : weight of the Gaussian prior on the coefficients, per
        correspondence pair and model vertex (a ridge penalty; larger keeps
        shapes nearer the mean).
    residual_sigma_mm : width of the local residual transfer onto landmarks
        (0 turns it off).
    max_sd : coefficients are kept within +-max_sd standard deviations (the
        plausible shape space: a small atlas extrapolated far gives
        nonsense landmarks even where the surface still fits).
    seen : the subject image's field of view; for a vertebra cut by the image's edge, model
        points beyond it and the mesh's cut face are not matched (None: the whole vertebra was
        scanned)."""
    rng = np.random.default_rng(seed)
    subject = trimesh.Trimesh(vertices, faces, process=False)
    dense = np.asarray(vertices)
    sub = dense[rng.choice(len(dense), min(n_points, len(dense)), replace=False)]
    if seen is not None:  # the cut face is the image's edge, not bone surface
        dense, sub = dense[seen.inside(dense)], sub[seen.inside(sub)]
    tree = cKDTree(dense)
    n, k = model.n_vertices, len(model.stdev)
    basis = model.modes[:, :n] * model.stdev[:, None, None]  # (K, N, 3) mm per unit coefficient
    coeffs = np.zeros(k)
    pose = min(
        (rigid_icp(model.mean, sub, p, iterations=25) for p in _start_poses(model.mean, sub)), key=lambda r: r[1]
    )[0]
    prev = np.inf
    for _ in range(iterations):
        shape = model.mean + np.tensordot(coeffs, basis, axes=1)
        world = apply(pose, shape)
        d1, j1 = tree.query(world)
        d2, j2 = cKDTree(world).query(sub)
        own = np.arange(n) if seen is None else np.nonzero(seen.inside(world))[0]  # model points that were scanned
        idx = np.concatenate([own, j2])
        target = np.concatenate([dense[j1[own]], sub])
        dist = np.concatenate([d1[own], d2])
        keep = dist <= 3.0 * max(np.median(dist), 1e-6)
        idx, target = idx[keep], target[keep]
        pose = kabsch(shape[idx], target)
        if k:
            local = (target - pose[:3, 3]) @ pose[:3, :3]  # into the model frame
            a = basis[:, idx].reshape(k, -1).T  # (3m, K)
            r = (local - model.mean[idx]).ravel()
            w = len(idx) / n  # the prior weighs like one observation per model vertex
            coeffs = np.clip(np.linalg.solve(a.T @ a + regularisation * w * np.eye(k), a.T @ r), -max_sd, max_sd)
        rms = float(np.sqrt(np.mean(dist[keep] ** 2)))
        if abs(prev - rms) < 1e-4:
            break
        prev = rms
    shape, marks = model.instance(coeffs)
    world, marks_w = apply(pose, shape), apply(pose, marks)
    fitted = trimesh.Trimesh(world, model.faces, process=False)
    if residual_sigma_mm > 0:
        closest, _, _ = trimesh.proximity.closest_point(subject, world)
        resid = closest - world
        for i, p in enumerate(marks_w):
            w = np.exp(-0.5 * (np.linalg.norm(world - p, axis=1) / residual_sigma_mm) ** 2)
            # a landmark far from the surface (a target deep in the body) gets a
            # damped share, not the full residual of the nearest patch
            marks_w[i] = p + (w @ resid) / max(w.sum(), 1.0)
    return SsmFit(pose, coeffs, world, marks_w, surface_rmse(fitted, subject, seed=seed, seen=seen))
