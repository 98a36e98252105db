"""Watertight surface meshes from voxel masks (marching cubes, scikit-image)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage
from skimage import measure


@dataclass
class MaskMesh:
    """A vertebra surface.

    vertices : (N, 3) float64, world RAS+ mm.
    faces : (M, 3) int32, counter-clockwise seen from outside (outward normals).
    kept : (X, Y, Z) bool, the mask component the mesh encloses.
    """

    vertices: np.ndarray
    faces: np.ndarray
    kept: np.ndarray
    watertight: bool
    volume_mm3: float
    area_mm2: float
    dropped_voxels: int


def largest_component(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """The largest 26-connected component of ``mask`` and the voxels left out."""
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return mask.astype(bool), 0
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    keep = lab == int(np.argmax(sizes))
    return keep, int(mask.sum() - keep.sum())


def mask_to_mesh(mask: np.ndarray, affine: np.ndarray, smooth_sigma_vox: float = 0.5) -> MaskMesh:
    """Mesh the largest component of ``mask`` (X, Y, Z bool) on a grid with ``affine``.

    The mask is padded (so the surface closes), lightly blurred (so the
    surface is not a staircase) and cut at 0.5, which keeps the enclosed
    volume within a few percent of the voxel count.
    """
    keep, dropped = largest_component(mask)
    idx = np.argwhere(keep)
    lo, hi = idx.min(axis=0), idx.max(axis=0) + 1
    pad = 2
    box = np.pad(keep[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]].astype(np.float32), pad)
    if smooth_sigma_vox > 0:
        box = ndimage.gaussian_filter(box, smooth_sigma_vox)
    verts, faces, _, _ = measure.marching_cubes(box, level=0.5)
    ijk = verts.astype(np.float64) + (lo - pad)
    world = ijk @ affine[:3, :3].T + affine[:3, 3]
    mesh = trimesh.Trimesh(world, faces, process=True)
    if not mesh.is_watertight:  # marching cubes on a padded mask closes; repair the rare ambiguous case
        trimesh.repair.fill_holes(mesh)
        trimesh.repair.fix_normals(mesh)
    if mesh.volume < 0:
        mesh.invert()
    return MaskMesh(
        vertices=np.asarray(mesh.vertices, np.float64),
        faces=np.asarray(mesh.faces, np.int32),
        kept=keep,
        watertight=bool(mesh.is_watertight),
        volume_mm3=float(mesh.volume),
        area_mm2=float(mesh.area),
        dropped_voxels=dropped,
    )
