"""Atlases: annotated vertebra meshes per level, from which shape models are built.

**Phantom atlas** (the default): phantom subjects with seeds
``atlas_first_seed ... + atlas_subjects - 1``, one level each, imported with
the pipeline's own import parameters (so atlas meshes look like dataset
meshes), expressed in each vertebra's frame (x right, y anterior, z superior,
mm). Their annotations are the phantoms' pedicle ground truth: entry on the
posterior cortex along the pedicle axis, target in the anterior third of the
body (or at the midline).

**User atlas**: a CSV with one row per annotated vertebra::

    subject,level,mesh,annotations[,frame]
    case01,L1,case01/L1.stl,case01/L1.mrk.json,RAS

``mesh`` is any closed surface trimesh reads (STL, PLY, OBJ, OFF) in world
mm, ``frame`` its axes (RAS, the default, or LPS: Slicer's model export);
``annotations`` a 3D Slicer markups file (see ``anatomy.markups``). Paths are
relative to the CSV. A member without both sides annotated, or whose mesh
cannot be read, is left out of the level's model with a note.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import trimesh

from . import ctmesh
from .anatomy import totalseg
from .anatomy.levels import PROCEDURE_LEVELS
from .anatomy.markups import read_trajectories
from .anatomy.phantom import PhantomSpec, make_phantom
from .config import ImportParams, SsmParams
from .errors import ConfigError, InputError
from .geometry.ssm import AtlasShape
from .store.hashing import DigestCache

ATLAS_COLUMNS = ("subject", "level", "mesh", "annotations")

#: The version of the phantom atlas's shapes: the phantom generator version whose vertebrae it
#: holds, kept apart from ``PHANTOM_VERSION``. Atlas meshes come from the phantoms' vertebra masks,
#: never from their HU, so a change to the rendering (tissue, organs, contrast, noise, cortex HU)
#: moves no shape model and no real CT's plans. ``tests/test_atlas_shapes.py`` pins the atlas's
#: vertebrae and fails when a phantom change moves them; then bump this, re-package the shape
#: models (``python -m xspine_data.package_models``) and check the real CTs' acceptance per level
#: (``benchmarks/bench_plan.py``). The phantom generator was at "7" when it was set; the keys still
#: name it ``phantom_version``, so that setting it moved no key.
ATLAS_VERSION = "7"


@dataclass(frozen=True)
class AtlasRow:
    subject: str
    level: str
    mesh: str
    annotations: str
    frame: str


def phantom_specs(params: SsmParams, level: str) -> list[PhantomSpec]:
    first = params.atlas_first_seed
    return [PhantomSpec(seed=s, levels=(level,)) for s in range(first, first + params.atlas_subjects)]


def read_atlas_csv(path: str | Path) -> list[AtlasRow]:
    """Rows of a user atlas CSV, paths made absolute; a bad file is a ConfigError naming it."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"Expected an atlas CSV. Got {path}, which does not exist.")
    try:
        df = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except Exception as e:  # pandas raises many types for a bad file
        raise ConfigError(f"{path}: cannot read the atlas ({type(e).__name__}: {e}).") from None
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in ATLAS_COLUMNS if c not in df.columns]
    extra = [c for c in df.columns if c not in ATLAS_COLUMNS + ("frame",)]
    if missing or extra:
        raise ConfigError(
            f"{path}: expected columns {list(ATLAS_COLUMNS)} (+ optional frame). "
            f"Got missing {missing}, unknown {extra} instead."
        )
    rows, seen = [], set()
    for i, r in enumerate(df.to_dict("records")):
        level, frame = r["level"].strip(), (r.get("frame", "") or "RAS").strip().upper()
        if (r["subject"].strip(), level) in seen:
            raise ConfigError(f"{path} line {i + 2}: subject {r['subject'].strip()!r} has {level} twice.")
        seen.add((r["subject"].strip(), level))
        if level not in PROCEDURE_LEVELS:
            raise ConfigError(f"{path} line {i + 2}: expected a level in T1-L5. Got {level!r} instead.")
        if frame not in ("RAS", "LPS"):
            raise ConfigError(f"{path} line {i + 2}: expected frame RAS or LPS. Got {frame!r} instead.")
        rows.append(
            AtlasRow(
                r["subject"].strip(),
                level,
                str((path.parent / r["mesh"].strip()).resolve()),
                str((path.parent / r["annotations"].strip()).resolve()),
                frame,
            )
        )
    return rows


def atlas_levels(params: SsmParams) -> set[str]:
    """Levels the atlas covers."""
    if params.is_phantom:
        return set(PROCEDURE_LEVELS)
    return {r.level for r in read_atlas_csv(params.atlas)}


def inputs_for(params: SsmParams, import_params: ImportParams, level: str, cache: DigestCache) -> dict:
    """What identifies a level's atlas besides the SSM params (no paths: digests and seeds)."""
    if params.is_phantom:
        return {
            "level": level,
            "atlas": "phantom",
            "seeds": [s.seed for s in phantom_specs(params, level)],
            "phantom_version": ATLAS_VERSION,
            "import_version": ctmesh.VERSION,  # the atlas meshes are made as the import stage makes them
            "import": import_params.to_dict(),
        }
    members = [  # a list in CSV order: the first member is the template
        {
            "subject": r.subject,
            "mesh": _digest(cache, r.mesh),
            "annotations": _digest(cache, r.annotations),
            "frame": r.frame,
        }
        for r in read_atlas_csv(params.atlas)
        if r.level == level
    ]
    return {"level": level, "atlas": "csv", "members": members}


def _digest(cache: DigestCache, path: str) -> str:
    try:
        return cache.digest(Path(path))
    except OSError:
        return "missing"  # reported when the member is loaded; the key still changes once it appears


def members_for(params: SsmParams, inputs: dict) -> tuple[list[AtlasShape], list[str]]:
    """The level's usable atlas members and notes on the ones left out."""
    level = inputs["level"]
    if inputs["atlas"] == "phantom":
        imp = ImportParams(**inputs["import"])
        return [phantom_member(spec, level, imp) for spec in phantom_specs(params, level)], []
    members, notes = [], []
    for r in read_atlas_csv(params.atlas):
        if r.level != level:
            continue
        try:
            members.append(user_member(r))
        except InputError as e:
            notes.append(str(e))
    return members, notes


def phantom_member(spec: PhantomSpec, level: str, import_params: ImportParams) -> AtlasShape:
    """One phantom vertebra, imported like a dataset subject, in its own frame."""
    ph = make_phantom(spec)
    ct = totalseg.Volume(ph.ct, ph.affine, spec.to_uri())
    seg = totalseg.Segmentation(ph.labels, "v2", "phantom")
    params = ImportParams(**{**import_params.to_dict(), "levels": level})
    mesh = ctmesh.process(f"atlas-{spec.seed}", ct, seg, "phantom", params)["meshes"][level]
    truth = ph.truth["levels"][level]
    centre, axes = np.asarray(truth["centre"]), np.asarray(truth["axes"])
    local = lambda p: (np.asarray(p) - centre) @ axes  # noqa: E731 - world -> vertebra frame
    peds = truth["pedicles"]
    marks = np.array([local(peds[s][k]) for s in ("left", "right") for k in ("entry", "target")])
    return AtlasShape(f"phantom-{spec.seed}", local(mesh.vertices), mesh.faces, marks)


def user_member(row: AtlasRow) -> AtlasShape:
    """One row of a user atlas: its mesh and both sides' annotations, world RAS+ mm."""
    try:
        mesh = trimesh.load(row.mesh, force="mesh")
    except Exception as e:  # trimesh raises many types on a bad file
        raise InputError(
            f"cannot read the atlas mesh ({type(e).__name__}: {e})", subject=row.subject, file=row.mesh
        ) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) < 100:
        raise InputError("atlas mesh has fewer than 100 triangles", subject=row.subject, file=row.mesh)
    if not mesh.is_watertight:
        raise InputError("atlas mesh is not closed (watertight)", subject=row.subject, file=row.mesh)
    if mesh.volume < 0:
        mesh.invert()
    v = np.asarray(mesh.vertices, np.float64)
    if row.frame == "LPS":
        v = v * np.array([-1.0, -1.0, 1.0])  # a half-turn about z: orientation (face winding) is kept
    traj = read_trajectories(row.annotations, row.subject)
    missing = [s for s in ("left", "right") if s not in traj]
    if missing:
        raise InputError(
            f"annotations lack the {' and '.join(missing)} trajectory", subject=row.subject, file=row.annotations
        )
    marks = np.array([traj[s][k] for s in ("left", "right") for k in (0, 1)])
    return AtlasShape(row.subject, v, np.asarray(mesh.faces), marks)
