"""Stage ``plan`` (per vertebra): propagated, filtered transpedicular trajectories.

Inputs: the vertebra's mesh (from the subject's import store) and its
level's shape model (from the ``ssm`` stage); see ``xspine_data.planning``.

Plan store (one Zarr group)::

    pose              (4, 4) float64  SSM model frame -> world RAS+ mm
    coeffs            (K,) float64    shape coefficients (stdev units)
    fit_vertices      (N, 3) float32  the fitted model surface, world mm (faces: the SSM's)
    trajectories      (2, 2, 3) float64  [left, right] x [entry, target], world mm
    reference         (2, 2, 3) float64  the propagated (entry, target) before the search
    isthmus/<side>    (P, 3) float64  outline of the isthmus cross-section, world mm
    attrs: subject, level, sides (the table rows), frame
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from ..anatomy.levels import planned_as
from ..config import Pipeline, PlanParams
from ..errors import InputError
from ..geometry.ssm import FieldOfView
from ..manifest import SubjectInput
from ..planning import SIDES, SidePlan, plan_vertebra
from ..store.hashing import DigestCache, artifact_key
from ..store.tables import CAT, LEVEL, XYZ, table_schema
from . import import_ct
from . import ssm as ssm_stage
from .base import BuildPlan, Unit, mark_cached

NAME = "plan"
VERSION = "2"  # 2: the target drawn back from the far cortex; cut vertebrae fitted on what was scanned

SCHEMAS = {
    "trajectories": table_schema(
        "trajectories",
        [
            ("subject", CAT, "subject id (the manifest's)"),
            ("dataset", CAT, "dataset name (the manifest's)"),
            ("level", LEVEL, "vertebral level, a categorical in anatomical order (C1-C7, T1-T12, T13, L1-L5, L6, S1)"),
            ("side", CAT, "left | right (patient)"),
            ("trajectory", pa.string(), "id: subject/level/side"),
            ("key", pa.string(), "the plan object"),
            ("import_key", pa.string(), "key of the subject's import object"),
            ("ssm_key", pa.string(), "key of the level's shape-model object"),
            ("accepted", pa.bool_(), "the trajectory passed every check and has episodes"),
            ("reason", pa.string(), 'why not accepted ("" when accepted)'),
            ("entry_mm", XYZ, "on the bone surface"),
            ("target_mm", XYZ, "planned tip position at full depth, world RAS+ mm"),
            ("direction", XYZ, "unit, entry -> target"),
            ("length_mm", pa.float64(), "entry to target, mm"),
            ("mean_wall_mm", pa.float64(), "clearance of the axis, from full docking to the target"),
            ("min_wall_mm", pa.float64(), "smallest clearance of the axis to the bone surface, mm"),
            ("dock_depth_mm", pa.float64(), "entry -> where the 2 mm cylinder is fully in the bone"),
            ("breach", pa.bool_(), "the cylinder touches the surface after docking (python-fcl)"),
            ("ssm_rmse_mm", pa.float64(), "surface fit error of the level's SSM"),
            ("n_candidates", pa.int32(), "parallel candidate lines searched"),
            ("n_valid", pa.int32(), "candidates that passed the screen"),
            ("offset_mm", pa.float64(), "chosen entry offset from the propagated one"),
            ("tilt_deg", pa.float64(), "chosen tilt from the propagated axis, degrees"),
            ("transverse_deg", pa.float64(), "medial angle in the vertebra frame"),
            ("sagittal_deg", pa.float64(), "caudal angle in the vertebra frame"),
            ("reference_entry_mm", XYZ, "propagated from the atlas, before the search"),
            ("reference_target_mm", XYZ, "propagated from the atlas, before the search"),
            ("isthmus_found", pa.bool_(), "the pedicle isthmus was measured"),
            ("isthmus_centre_mm", XYZ, "centre of the isthmus cross-section, world RAS+ mm"),
            ("isthmus_normal", XYZ, "plane normal (the trajectory direction)"),
            ("isthmus_width_mm", pa.float64(), "mediolateral"),
            ("isthmus_height_mm", pa.float64(), "craniocaudal extent of the isthmus, mm"),
            ("isthmus_area_mm2", pa.float64(), "isthmus cross-section area, mm^2"),
            ("planned_as", LEVEL, "the level whose shape model planned it: the level, T12 for T13, L5 for L6"),
            ("split", CAT, 'train | val | test, set by the splits stage ("" before it)'),
            ("stale", pa.bool_(), "kept from an earlier build because this one failed for its subject"),
        ],
        "one row per pedicle, accepted or not (stage plan)",
    ),
}

#: a mesh smaller than this is a fragment, not a vertebra to plan on
MIN_MESH_FACES = 500


def key_for(params: PlanParams, inputs: dict) -> str:
    return artifact_key(NAME, VERSION, params.to_dict(), inputs)


def params(pipeline: Pipeline) -> PlanParams:
    return pipeline.plan


def plan_units(plan: BuildPlan, store, cache: DigestCache) -> None:
    """One unit per imported vertebra; a level without a shape model gets rejected rows saying so."""
    p = params(plan.pipeline)
    models = {u.level: u for u in plan.of(ssm_stage.NAME)}
    imported, waiting = import_ct.imported_levels(plan)
    if waiting:
        plan.pending[NAME] = waiting
    for imp, levels in imported:
        for lv in levels:
            u = Unit(NAME, imp.subject, lv, payload=imp.payload)
            plan.units.append(u)
            model = models.get(planned_as(lv))  # a transitional vertebra: its neighbour's model
            u.inputs = {"subject": imp.subject, "level": lv, "import": imp.key, "ssm": model.key if model else ""}
            if model is None:
                u.status = "skipped"
                u.rows = {
                    "trajectories": rejected_rows(
                        imp.payload, lv, u.inputs, "", f"no atlas members for level {planned_as(lv)}"
                    )
                }
                continue
            if model.status == "failed":
                u.status, u.error = "failed", f"the shape model of {planned_as(lv)} failed to build: {model.error}"
                # rejected rows stand in for the pedicles unless an earlier build's rows are kept
                u.rows = {"trajectories": rejected_rows(imp.payload, lv, u.inputs, "", u.error)}
                continue
            u.key = key_for(p, u.inputs)
            mark_cached(u, store)


def failed_rows(u: Unit) -> dict[str, list[dict]]:
    """A unit that failed to build: every pedicle gets a stand-in row naming the failure (unless older rows survive)."""
    return {"trajectories": rejected_rows(u.payload, u.level, u.inputs, "", f"planning failed: {u.error}")}


def run(subject: SubjectInput, params: PlanParams, inputs: dict, key: str, store) -> dict[str, list[dict]]:
    sid, level = subject.subject, inputs["level"]
    g = store.open_object("import", inputs["import"])
    where = f"{store.object_path('import', inputs['import'])} meshes/{level}"
    if f"meshes/{level}/vertices" not in g:
        raise InputError(f"no mesh of {level} in the subject store", subject=sid, file=where)
    vertices = np.asarray(g[f"meshes/{level}/vertices"][...])
    faces = np.asarray(g[f"meshes/{level}/faces"][...])
    problem = mesh_problem(vertices, faces)
    if problem:
        rows = rejected_rows(subject, level, inputs, key, f"mesh unusable: {problem}")
        store.write_object(NAME, key, {}, {"subject": sid, "level": level}, _meta(params, inputs, rows))
        return {"trajectories": rows}
    model = ssm_stage.load(store, inputs["ssm"])
    seed = int(key[:8], 16)  # the subsampling of the fit is seeded from the key
    source = g.attrs.get("source")  # the input image's grid: a vertebra its edge cuts is fitted on what was scanned
    seen = FieldOfView(np.asarray(source["affine"]), tuple(source["shape"])) if source else None
    fit, sides = plan_vertebra(model, vertices, faces, params, seed=seed, seen=seen)
    rows = [_row(subject, level, inputs, key, fit.rmse_mm, sp) for sp in sides]
    arrays = {
        "pose": (fit.pose, None),
        "coeffs": (fit.coeffs, None),
        "fit_vertices": (fit.vertices.astype(np.float32), None),
        "trajectories": (np.array([[sp.corridor.entry, sp.corridor.target] for sp in sides]), None),
        "reference": (np.array([[sp.reference_entry, sp.reference_target] for sp in sides]), None),
    }
    for sp in sides:
        if sp.isthmus is not None:
            arrays[f"isthmus/{sp.side}"] = (sp.isthmus.polygon, None)
    attrs = {"subject": sid, "level": level, "frame": "world RAS+ mm", "sides": list(SIDES)}
    store.write_object(NAME, key, arrays, attrs, _meta(params, inputs, rows))
    return {"trajectories": rows}


def mesh_problem(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Why a vertebra mesh cannot be planned on ('' if it can)."""
    import trimesh

    if len(faces) < MIN_MESH_FACES:
        return f"{len(faces)} triangles (under {MIN_MESH_FACES}: a fragment)"
    if not np.all(np.isfinite(vertices)):
        return "non-finite vertex coordinates"
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if not mesh.is_watertight:
        return "not closed (watertight)"
    if mesh.volume < 1000.0:
        return f"encloses {mesh.volume / 1000:.2f} ml (under 1 ml)"
    return ""


def _meta(params: PlanParams, inputs: dict, rows: list[dict]) -> dict:
    return {"version": VERSION, "params": params.to_dict(), "inputs": inputs, "rows": {"trajectories": rows}}


_ZERO3 = [0.0, 0.0, 0.0]


def rejected_rows(subject: SubjectInput, level: str, inputs: dict, key: str, reason: str) -> list[dict]:
    """Rows for a vertebra that could not be planned at all (no numbers to report)."""
    return [
        {
            **_ids(subject, level, side, inputs, key),
            "accepted": False,
            "reason": reason,
            "entry_mm": _ZERO3,
            "target_mm": _ZERO3,
            "direction": _ZERO3,
            "length_mm": 0.0,
            "mean_wall_mm": 0.0,
            "min_wall_mm": 0.0,
            "dock_depth_mm": 0.0,
            "breach": False,
            "ssm_rmse_mm": 0.0,
            "n_candidates": 0,
            "n_valid": 0,
            "offset_mm": 0.0,
            "tilt_deg": 0.0,
            "transverse_deg": 0.0,
            "sagittal_deg": 0.0,
            "reference_entry_mm": _ZERO3,
            "reference_target_mm": _ZERO3,
            **_no_isthmus(),
        }
        for side in SIDES
    ]


def _ids(subject: SubjectInput, level: str, side: str, inputs: dict, key: str) -> dict:
    return {
        "subject": subject.subject,
        "dataset": subject.dataset,
        "level": level,
        "side": side,
        "trajectory": f"{subject.subject}/{level}/{side}",
        "key": key,
        "import_key": inputs.get("import", ""),
        "ssm_key": inputs.get("ssm", ""),
    }


def _no_isthmus() -> dict:
    return {
        "isthmus_found": False,
        "isthmus_centre_mm": _ZERO3,
        "isthmus_normal": _ZERO3,
        "isthmus_width_mm": 0.0,
        "isthmus_height_mm": 0.0,
        "isthmus_area_mm2": 0.0,
    }


def _row(subject: SubjectInput, level: str, inputs: dict, key: str, rmse: float, sp: SidePlan) -> dict:
    c = sp.corridor
    ist = sp.isthmus
    isthmus = (
        _no_isthmus()
        if ist is None
        else {
            "isthmus_found": True,
            "isthmus_centre_mm": [float(v) for v in ist.centre],
            "isthmus_normal": [float(v) for v in ist.normal],
            "isthmus_width_mm": ist.width_mm,
            "isthmus_height_mm": ist.height_mm,
            "isthmus_area_mm2": ist.area_mm2,
        }
    )
    return {
        **_ids(subject, level, sp.side, inputs, key),
        "accepted": sp.accepted,
        "reason": sp.reason,
        "entry_mm": [float(v) for v in c.entry],
        "target_mm": [float(v) for v in c.target],
        "direction": [float(v) for v in c.direction],
        "length_mm": c.length_mm,
        "mean_wall_mm": c.mean_wall_mm,
        "min_wall_mm": c.min_wall_mm,
        "dock_depth_mm": c.depth_in_mm,
        "breach": c.breach,
        "ssm_rmse_mm": float(rmse),
        "n_candidates": sp.n_candidates,
        "n_valid": sp.n_valid,
        "offset_mm": sp.offset_mm,
        "tilt_deg": sp.tilt_deg,
        "transverse_deg": sp.transverse_deg,
        "sagittal_deg": sp.sagittal_deg,
        "reference_entry_mm": [float(v) for v in sp.reference_entry],
        "reference_target_mm": [float(v) for v in sp.reference_target],
        **isthmus,
    }
