"""Subject volumes: a CT and its vertebra masks on the store's grid, with materials and meshes.

The processing of the ``import`` stage, used as well by the phantom atlas
(``xspine_data.atlas``) so that atlas meshes are made exactly as dataset
meshes are. Steps: take each vertebra's largest connected component on the
source grid, crop to the configured levels plus a margin, resample onto an
isotropic RAS grid (CT trilinear then smoothed; vertebra masks by per-label
interpolation, smoothing and a 0.5 cut, which keeps labels exclusive),
assign materials, mesh each vertebra.

``VERSION`` is part of the import stage's keys and of the phantom atlas's:
bump it when the same inputs give other outputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .anatomy import totalseg
from .anatomy.levels import SPINE_LEVELS, STORE_IDS, with_transitional
from .config import ImportParams
from .errors import InputError
from .geometry.mesh import largest_component, mask_to_mesh
from .geometry.resample import Grid, index_box_to_world, resample
from .sim.materials import assign_materials

VERSION = "1"


#: Below this a vertebra is a sliver at the scan or crop edge, not one to plan on.
MIN_VERTEBRA_ML = 0.5


@dataclass
class _Part:
    """One vertebra on the source grid: its largest connected component.

    box : tight index box (slices) of the component; mask : (bool) within it.
    """

    level: str
    label: int
    box: tuple
    mask: np.ndarray
    dropped_voxels: int
    truncated: bool  # touches the border of the input image


def process(sid: str, ct: totalseg.Volume, seg: totalseg.Segmentation, seg_file: str, params: ImportParams) -> dict:
    parts = _source_parts(sid, seg, seg_file, params)
    grid = _crop_grid(ct, parts, params)
    hu = resample(ct.data, ct.affine, grid, order=1, cval=-1000.0)
    if params.ct_smooth_sigma_mm > 0:
        hu = ndimage.gaussian_filter(hu, params.ct_smooth_sigma_mm / params.spacing_mm)
    hu = np.clip(np.rint(hu), -1024, 3071).astype(np.int16)
    labels = _resample_labels(ct.affine, parts, grid, params)
    materials = assign_materials(hu, labels > 0, params.air_below_hu, params.bone_above_hu)

    meshes, boxes, notes = {}, {}, []
    out_boxes = ndimage.find_objects(labels)
    for p in parts:
        box = out_boxes[p.label - 1] if p.label <= len(out_boxes) else None
        mask = labels[box] == p.label if box is not None else None
        if mask is None or mask.sum() * grid.spacing**3 / 1000.0 < MIN_VERTEBRA_ML:
            notes.append(f"{p.level} skipped: under {MIN_VERTEBRA_ML} ml on the output grid")
            continue
        aff = grid.affine.copy()
        aff[:3, 3] += grid.spacing * np.array([s.start for s in box])
        meshes[p.level] = mask_to_mesh(mask, aff, params.mesh_smooth_sigma_vox)
        boxes[p.level] = aff
    if not meshes:
        raise InputError(
            f"no vertebra of levels {params.levels} large enough to mesh ({'; '.join(notes)})",
            subject=sid,
            file=seg_file,
        )
    return {
        "grid": grid,
        "ct": hu,
        "labels": labels,
        "materials": materials,
        "meshes": meshes,
        "levels": [lv for lv in SPINE_LEVELS if lv in meshes],
        "box_affines": boxes,
        "parts": {p.level: p for p in parts},
        "notes": notes,
        "src_voxel_ml": abs(np.linalg.det(ct.affine[:3, :3])) / 1000.0,
    }


def _source_parts(sid: str, seg: totalseg.Segmentation, seg_file: str, params: ImportParams) -> list[_Part]:
    """The largest component of each wanted vertebra (stray voxels would blow up the crop).
    A transitional vertebra (T13, L6) is wanted with the level it is planned as."""
    boxes = ndimage.find_objects(seg.labels)
    parts = []
    for lv in with_transitional(params.level_list):
        k = STORE_IDS[lv]
        if k > len(boxes) or boxes[k - 1] is None:
            continue
        b = boxes[k - 1]
        keep, dropped = largest_component(seg.labels[b] == k)
        idx = np.argwhere(keep)
        lo, hi = idx.min(axis=0), idx.max(axis=0) + 1
        tight = tuple(slice(s.start + a, s.start + z) for s, a, z in zip(b, lo, hi))
        truncated = any(s.start == 0 or s.stop == n for s, n in zip(tight, seg.labels.shape))
        parts.append(_Part(lv, k, tight, keep[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], dropped, truncated))
    if not parts:
        found = sorted({int(v) for v in np.unique(seg.labels)} - {0})
        raise InputError(
            f"no vertebra of levels {params.levels} in the segmentation "
            f"(read as {seg.label_map}, {seg.map_source}; store ids found {found})",
            subject=sid,
            file=seg_file,
        )
    return parts


def _crop_grid(ct: totalseg.Volume, parts: list[_Part], params: ImportParams) -> Grid:
    """Output grid: world box of the kept vertebrae + margin (+ context head- and footwards), at least
    ``box_mm`` wide and deep round its centre, within the image."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for p in parts:
        wlo, whi = index_box_to_world(ct.affine, [s.start for s in p.box], [s.stop - 1 for s in p.box])
        lo, hi = np.minimum(lo, wlo), np.maximum(hi, whi)
    ilo, ihi = index_box_to_world(ct.affine, [0, 0, 0], np.array(ct.data.shape) - 1)
    reach = np.array([params.margin_mm, params.margin_mm, params.margin_mm + params.context_mm])
    lo, hi = lo - reach, hi + reach
    half = np.maximum((hi - lo) / 2, [params.box_mm / 2, params.box_mm / 2, 0.0])
    centre = (lo + hi) / 2
    return Grid.covering(np.maximum(centre - half, ilo), np.minimum(centre + half, ihi), params.spacing_mm)


def _resample_labels(src_affine: np.ndarray, parts: list[_Part], grid: Grid, params: ImportParams) -> np.ndarray:
    """Label-preserving resampling: each vertebra's indicator is interpolated,
    smoothed and cut at 0.5; where two overlap, the larger value wins."""
    labels = np.zeros(grid.shape, np.uint8)
    best = np.zeros(grid.shape, np.float32)
    inv = np.linalg.inv(grid.affine)
    for p in parts:
        pad = 2
        indicator = np.pad(p.mask.astype(np.float32), pad)
        sub_aff = src_affine.copy()
        sub_aff[:3, 3] = src_affine[:3, :3] @ (np.array([s.start for s in p.box]) - pad) + src_affine[:3, 3]
        wlo, whi = index_box_to_world(sub_aff, [0, 0, 0], np.array(indicator.shape) - 1)
        olo = np.maximum(np.floor(inv[:3, :3] @ wlo + inv[:3, 3]).astype(int) - 1, 0)
        ohi = np.minimum(np.ceil(inv[:3, :3] @ whi + inv[:3, 3]).astype(int) + 2, grid.shape)
        if np.any(ohi <= olo):
            continue
        osl = tuple(slice(a, b) for a, b in zip(olo, ohi))
        val = resample(indicator, sub_aff, grid, osl, order=1, cval=0.0)
        if params.mask_smooth_sigma_mm > 0:
            val = ndimage.gaussian_filter(val, params.mask_smooth_sigma_mm / params.spacing_mm)
        win = (val > 0.5) & (val > best[osl])
        best[osl] = np.where(win, val, best[osl])
        labels[osl] = np.where(win, np.uint8(p.label), labels[osl])
    return labels
