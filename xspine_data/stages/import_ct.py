"""Stage ``import`` (per subject): CT + TotalSegmentator masks -> subject store.

Steps: load and validate (3-D, finite, same grid and affine), read the
segmentation in any format and label map (TotalSegmentator v1/v2
multilabel or folder, VerSe's mask with its centroid file), crop to the configured levels
plus a margin, resample onto an isotropic RAS grid (CT trilinear then
smoothed; vertebra masks by per-label interpolation, smoothing and a 0.5 cut,
which keeps labels exclusive), assign materials, mesh each vertebra.

Subject store (one Zarr group)::

    ct          (X, Y, Z) int16   HU on the output grid
    labels      (X, Y, Z) uint8   store ids of the kept levels (TotalSegmentator v2; T13 118, L6 119)
    materials   (X, Y, Z) uint8   0 air, 1 soft tissue, 2 bone
    meshes/<level>/vertices  (N, 3) float64  world RAS+ mm
    meshes/<level>/faces     (M, 3) int32    outward-facing triangles
    attrs: subject, affine (voxel index -> world RAS+ mm), spacing_mm,
           levels, label_map, label_map_source, materials, source,
           centroids (VerSe's annotated centroids, level -> world RAS+ mm; {} if none)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
from nibabel.orientations import aff2axcodes

from .. import ctmesh
from ..anatomy import totalseg, verse
from ..anatomy.levels import with_transitional
from ..anatomy.phantom import PHANTOM_VERSION, PhantomSpec, make_phantom
from ..config import ImportParams, Pipeline
from ..errors import InputError
from ..geometry.resample import Grid
from ..manifest import SubjectInput
from ..sim.materials import MATERIALS
from ..store.hashing import CorruptFile, DigestCache, artifact_key
from ..store.tables import CAT, LEVEL, XYZ, table_schema
from .base import BuildPlan, Unit, mark_cached

NAME = "import"
VERSION = ctmesh.VERSION  # its outputs are ctmesh's: bump that one (a change of its own: f"{ctmesh.VERSION}.1")

SCHEMAS = {
    "subjects": table_schema(
        "subjects",
        [
            ("subject", CAT, "subject id (the manifest's)"),
            ("dataset", CAT, "dataset name (the manifest's)"),
            ("key", pa.string(), "key of the subject's import object"),
            ("source", pa.string(), '"phantom:..." URI or "file"'),
            ("ct_digest", pa.string(), "sha256 of the CT file (or the phantom spec)"),
            ("seg_digest", pa.string(), "sha256 of the segmentation file or folder"),
            ("label_map", CAT, "label map the segmentation was read with: v2 | v1 | verse"),
            ("label_map_source", pa.string(), "how the label map was decided: header, manifest, file name or inferred"),
            ("source_shape", pa.list_(pa.int32(), 3), "voxel grid of the input CT"),
            ("source_spacing_mm", XYZ, "voxel spacing of the input CT, mm"),
            ("source_orientation", pa.string(), 'axis codes of the input, e.g. "LPS"'),
            ("shape", pa.list_(pa.int32(), 3), "voxel grid of the stored (cropped, isotropic) CT"),
            ("spacing_mm", pa.float64(), "isotropic voxel spacing of the stored CT, mm"),
            ("origin_mm", XYZ, "world RAS+ position of the stored CT's first voxel, mm"),
            ("levels", pa.list_(pa.string()), "levels imported, cranial to caudal"),
            ("n_vertebrae", pa.int32(), "number of vertebrae imported"),
            ("tags", pa.string(), "the manifest's tags (e.g. fracture)"),
            ("notes", pa.string(), "levels skipped and why; annotated centroids far from their masks"),
            ("split", CAT, 'train | val | test, set by the splits stage ("" before it)'),
            ("stale", pa.bool_(), "kept from an earlier build because this one failed for the subject"),
        ],
        "one row per imported subject (stage import)",
    ),
    "vertebrae": table_schema(
        "vertebrae",
        [
            ("subject", CAT, "subject id (the manifest's)"),
            ("dataset", CAT, "dataset name (the manifest's)"),
            ("level", LEVEL, "vertebral level, a categorical in anatomical order (C1-C7, T1-T12, T13, L1-L5, L6, S1)"),
            ("label", pa.int32(), "store id: TotalSegmentator v2 (T13 118, L6 119)"),
            ("key", pa.string(), "the subject store holding its mesh"),
            ("centroid_mm", XYZ, "mask centroid, world RAS+ mm"),
            ("bbox_min_mm", XYZ, "mask bounding box, lower corner, world RAS+ mm"),
            ("bbox_max_mm", XYZ, "mask bounding box, upper corner, world RAS+ mm"),
            ("volume_ml", pa.float64(), "mask voxels x voxel volume"),
            ("mesh_volume_ml", pa.float64(), "volume enclosed by the mesh, ml"),
            ("mesh_area_mm2", pa.float64(), "mesh surface area, mm^2"),
            ("n_vertices", pa.int32(), "mesh vertices"),
            ("n_faces", pa.int32(), "mesh triangles"),
            ("watertight", pa.bool_(), "the mesh is closed"),
            ("truncated", pa.bool_(), "mask touches the input image's border"),
            ("dropped_fragment_ml", pa.float64(), "mask outside its largest component"),
            ("planned_as", LEVEL, "the level whose shape model plans it: itself, T12 for T13, L5 for L6"),
            ("split", CAT, 'train | val | test, set by the splits stage ("" before it)'),
            ("stale", pa.bool_(), "kept from an earlier build because this one failed for the subject"),
        ],
        "one row per imported vertebra, T1-L5 and the transitional T13 and L6 (stage import)",
    ),
}


def unit_inputs(subject: SubjectInput, cache: DigestCache) -> dict:
    """What identifies a subject's import besides the params: ids and file digests.

    Raises InputError (naming the file and its manifest column) when an input does not exist
    or cannot be read, or a ``.gz`` input fails its CRC or length check."""
    if subject.is_phantom:
        try:
            spec = PhantomSpec.from_uri(subject.ct)
        except Exception as e:
            raise InputError(str(e), subject=subject.subject, file="ct column") from None
        return {"subject": subject.subject, "ct": spec.to_uri(), "phantom_version": PHANTOM_VERSION}
    out = {"subject": subject.subject, "label_map": subject.label_map}
    files = [("ct", subject.ct), ("seg", subject.seg)]
    if uses_verse(subject):
        ctd = verse.centroid_file(subject.seg)
        if ctd is not None:  # the annotated centroids change the rows: part of the key
            files.append(("centroids", str(ctd)))
    for role, path in files:
        p = Path(path)
        if not p.exists():
            raise InputError(f"file does not exist ({role} column)", subject=subject.subject, file=path)
        try:
            if p.is_dir():
                names = [f.name for f in p.iterdir() if f.name.endswith(totalseg.NIFTI_SUFFIXES)]
                out[role] = "tree:" + cache.tree_digest(p, names)
            else:
                out[role] = cache.digest(p)
        except CorruptFile as e:
            raise InputError(f"{e} ({role} column)", subject=subject.subject, file=e.path) from None
        except OSError as e:
            raise InputError(
                f"cannot read ({type(e).__name__}: {e.strerror or e})", subject=subject.subject, file=e.filename or path
            ) from None
    return out


def uses_verse(subject: SubjectInput) -> bool:
    """The subject's mask is read as VerSe's: ``label_map = "verse"``, or ``auto`` and a ``*_seg-vert_msk`` file."""
    return subject.label_map == "verse" or (
        subject.label_map == "auto" and subject.seg is not None and verse.is_verse_mask(subject.seg)
    )


def input_file(subject: SubjectInput) -> str | None:
    """The file an unforeseen failure of a subject's import blames: its CT."""
    return None if subject.is_phantom else subject.ct


def key_for(params: ImportParams, inputs: dict) -> str:
    return artifact_key(NAME, VERSION, params.to_dict(), inputs)


def params(pipeline: Pipeline) -> ImportParams:
    return pipeline.import_


def plan_units(plan: BuildPlan, store, cache: DigestCache) -> None:
    """One unit per manifest subject (a bad manifest row: a failed unit naming its cause)."""
    for err in plan.manifest.errors:
        plan.units.append(Unit(NAME, err.subject or "?", status="failed", error=err.cause, file=err.file))
    p = params(plan.pipeline)
    for s in sorted(plan.manifest.subjects, key=lambda s: s.subject):
        u = Unit(NAME, s.subject, payload=s)
        plan.units.append(u)
        try:
            u.inputs = unit_inputs(s, cache)
        except InputError as e:
            u.status, u.error, u.file = "failed", e.cause, e.file
            continue
        u.key = key_for(p, u.inputs)
        mark_cached(u, store)


def imported_levels(plan: BuildPlan) -> tuple[list[tuple[Unit, list[str]]], int]:
    """Import units with known outputs and the vertebra levels they hold, and how many still wait to be built."""
    out, waiting = [], 0
    for u in plan.of(NAME):
        if u.rows is not None:
            out.append((u, [r["level"] for r in u.rows["vertebrae"]]))
        elif u.status == "build":
            waiting += 1
    return out, waiting


def run(subject: SubjectInput, params: ImportParams, inputs: dict, key: str, store) -> dict[str, list[dict]]:
    """Import one subject into ``store`` under ``key``; return its manifest rows."""
    sid = subject.subject
    if subject.is_phantom:
        ph = make_phantom(PhantomSpec.from_uri(inputs["ct"]))  # the canonical spec the key names
        ct = totalseg.Volume(ph.ct, ph.affine, subject.ct)
        seg = totalseg.Segmentation(ph.labels, "v2", "phantom")
    else:
        ct = totalseg.load_volume(subject.ct, sid)
        if uses_verse(subject):
            seg = verse.read_mask(subject.seg, ct, sid, "manifest" if subject.label_map == "verse" else "file name")
        else:
            seg = totalseg.read_segmentation(subject.seg, ct, sid, subject.label_map)
    out = ctmesh.process(sid, ct, seg, "phantom" if subject.is_phantom else subject.seg, params)
    out["notes"].extend(_centroid_notes(seg, out, params))
    rows = _rows(subject, inputs, key, ct, seg, out)
    meta = {"version": VERSION, "params": params.to_dict(), "inputs": inputs, "rows": rows}
    attrs = {
        "subject": sid,
        "affine": out["grid"].affine.tolist(),
        "frame": "affine maps voxel index (i, j, k) to world RAS+ mm",
        "spacing_mm": params.spacing_mm,
        "levels": out["levels"],
        "label_map": seg.label_map,
        "label_map_source": seg.map_source,
        "labels": "store ids: TotalSegmentator v2, T13 118, L6 119",
        "centroids": {lv: [float(v) for v in c] for lv, c in seg.centroids.items() if lv in out["levels"]},
        "materials": list(MATERIALS),
        "meshes": (
            "meshes/<level>/vertices (N, 3) float64 world RAS+ mm; "
            "faces (M, 3) int32, counter-clockwise seen from outside"
        ),
        "source": {"shape": list(ct.data.shape), "affine": ct.affine.tolist()},
    }
    arrays = {"ct": (out["ct"], None), "labels": (out["labels"], None), "materials": (out["materials"], None)}
    for lv, m in out["meshes"].items():
        arrays[f"meshes/{lv}/vertices"] = (m.vertices, None)
        arrays[f"meshes/{lv}/faces"] = (m.faces, None)
    store.write_object(NAME, key, arrays, attrs, meta)
    return rows


def _centroid_notes(seg: totalseg.Segmentation, out: dict, params: ImportParams) -> list[str]:
    """Annotated centroids that disagree with the masks: far from the vertebra's, or of a wanted level with no mask."""
    notes = []
    wanted = with_transitional(params.level_list)
    for lv, c in seg.centroids.items():
        if lv not in out["meshes"]:
            if lv in wanted and lv not in out["parts"]:
                notes.append(f"{lv} annotated in {Path(seg.centroids_file).name} but not in the mask")
            continue
        m = out["meshes"][lv]
        aff = out["box_affines"][lv]
        centre = np.argwhere(m.kept).mean(axis=0) @ aff[:3, :3].T + aff[:3, 3]
        d = float(np.linalg.norm(centre - c))
        if d > verse.CENTROID_TOL_MM:
            notes.append(f"{lv}: annotated centroid {d:.1f} mm from its mask's (label off by a level?)")
    return notes


def _rows(subject: SubjectInput, inputs: dict, key: str, ct, seg, out) -> dict[str, list[dict]]:
    grid: Grid = out["grid"]
    vox_ml = grid.spacing**3 / 1000.0
    src_spacing = np.sqrt((ct.affine[:3, :3] ** 2).sum(axis=0))
    srow = {
        "subject": subject.subject,
        "dataset": subject.dataset,
        "key": key,
        "source": subject.ct if subject.is_phantom else "file",
        "ct_digest": inputs.get("ct", ""),
        "seg_digest": inputs.get("seg", ""),
        "label_map": seg.label_map,
        "label_map_source": seg.map_source,
        "source_shape": [int(n) for n in ct.data.shape],
        "source_spacing_mm": [float(v) for v in src_spacing],
        "source_orientation": "".join(aff2axcodes(ct.affine)),
        "shape": list(grid.shape),
        "spacing_mm": grid.spacing,
        "origin_mm": list(grid.origin),
        "levels": out["levels"],
        "n_vertebrae": len(out["levels"]),
        "tags": subject.tags,
        "notes": "; ".join(out["notes"]),
    }
    vrows = []
    for lv in out["levels"]:
        m, part = out["meshes"][lv], out["parts"][lv]
        idx = np.argwhere(m.kept)
        aff = out["box_affines"][lv]
        world = idx @ aff[:3, :3].T + aff[:3, 3]
        vrows.append(
            {
                "subject": subject.subject,
                "dataset": subject.dataset,
                "level": lv,
                "label": part.label,
                "key": key,
                "centroid_mm": [float(v) for v in world.mean(axis=0)],
                "bbox_min_mm": [float(v) for v in world.min(axis=0)],
                "bbox_max_mm": [float(v) for v in world.max(axis=0)],
                "volume_ml": float(len(idx) * vox_ml),
                "mesh_volume_ml": m.volume_mm3 / 1000.0,
                "mesh_area_mm2": m.area_mm2,
                "n_vertices": int(len(m.vertices)),
                "n_faces": int(len(m.faces)),
                "watertight": m.watertight,
                "truncated": part.truncated,
                "dropped_fragment_ml": part.dropped_voxels * out["src_voxel_ml"] + m.dropped_voxels * vox_ml,
            }
        )
    return {"subjects": [srow], "vertebrae": vrows}
