"""Stage ``ssm`` (per level): the level's shape model from the configured atlas.

Keyed by the atlas (phantom seeds and the import params that mesh them, or
the digests of a user atlas's files) and the SSM params, never by the
dataset's subjects, so adding subjects re-plans no one.

SSM store (one Zarr group)::

    mean              (N, 3) float64  mean vertices, model frame mm
    faces             (F, 3) int32    template topology, outward
    mean_landmarks    (4, 3) float64  left entry, left target, right entry, right target
    modes             (K, N + 4, 3) float64  orthonormal PCA modes (vertices, then landmarks)
    stdev             (K,) float64    mm along each mode
    registration_rmse (n,) float64    template -> member surface RMSE, mm
    attrs: level, members, landmarks, frame, notes

A shape model depends only on its key (atlas, import and SSM params, the phantom and import
code versions), never on the subjects, so it is the same for every user of a release:

- the packaged ``demo`` pipeline's models ship with the package
  (``xspine_data/recipes/ssm/ssm-<key>.npz``, written by ``python -m xspine_data.package_models``),
  so the demo's first build does not generate and register the atlas (28-53 s of CPU a level);
  a code or atlas change changes the key, and the level is built as before;
- with ``XSPINE_ATLAS_CACHE`` set to a folder, a level's model is taken from ``ssm-<key>.npz``
  there when present (and put there when built), so stores built on one machine share them.

A file holds arrays only (read with ``allow_pickle=False``) and the sha256 of its arrays, checked
on load: one that cannot be read or does not match is not used (the level is built instead).
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pyarrow as pa

from .. import atlas
from ..anatomy.levels import ALL_LEVELS, planned_as
from ..config import Pipeline, SsmParams
from ..errors import InputError
from ..geometry.ssm import LANDMARKS, ShapeModel, build_ssm
from ..store.hashing import DigestCache, artifact_key
from ..store.tables import LEVEL, table_schema
from . import import_ct
from .base import BuildPlan, Unit, mark_cached

NAME = "ssm"
VERSION = "1"

SCHEMAS = {
    "ssm": table_schema(
        "ssm",
        [
            ("level", LEVEL, "vertebral level, a categorical in anatomical order (C1-C7, T1-T12, T13, L1-L5, L6, S1)"),
            ("key", pa.string(), "key of the level's shape-model object"),
            ("atlas", pa.string(), '"phantom" or the atlas CSV'),
            ("n_members", pa.int32(), "atlas members the model was built from"),
            ("members", pa.list_(pa.string()), "their ids"),
            ("n_modes", pa.int32(), "PCA modes kept"),
            ("mode_stdev_mm", pa.list_(pa.float64()), "RMS vertex displacement at 1 sd, per mode"),
            ("template_vertices", pa.int32(), "vertices of the template mesh"),
            ("registration_rmse_mm", pa.float64(), "template -> member, mean over members"),
            ("registration_rmse_max_mm", pa.float64(), "template -> member, worst member"),
            ("notes", pa.string(), "atlas members left out and why"),
            ("stale", pa.bool_(), "kept from an earlier build because this one failed for its subject"),
        ],
        "one row per level's statistical shape model (stage ssm)",
    ),
}


def key_for(params: SsmParams, inputs: dict) -> str:
    # the atlas's path is not content: its files' digests are in ``inputs``
    p = dict(params.to_dict(), atlas="phantom" if params.is_phantom else "csv")
    return artifact_key(NAME, VERSION, p, inputs)


def params(pipeline: Pipeline) -> SsmParams:
    return pipeline.ssm


def check(pipeline: Pipeline) -> None:
    """A user atlas that cannot be read stops the build before any work (``ConfigError``)."""
    if not params(pipeline).is_phantom:
        atlas.read_atlas_csv(params(pipeline).atlas)


def plan_units(plan: BuildPlan, store, cache: DigestCache) -> None:
    """One unit per level that an imported subject holds and the atlas covers (T12 for a T13, L5 for an L6)."""
    p = params(plan.pipeline)
    covered = atlas.atlas_levels(p)
    imported, waiting = import_ct.imported_levels(plan)
    if waiting:
        plan.pending[NAME] = waiting
    wanted = {planned_as(lv) for _, lvs in imported for lv in lvs if planned_as(lv) in covered}
    for lv in sorted(wanted, key=ALL_LEVELS.index):
        u = Unit(NAME, level=lv, payload=lv, inputs=atlas.inputs_for(p, plan.pipeline.import_, lv, cache))
        u.key = key_for(p, u.inputs)
        mark_cached(u, store)
        plan.units.append(u)


CACHE_ENV = "XSPINE_ATLAS_CACHE"
PACKAGED = Path(__file__).resolve().parents[1] / "recipes" / "ssm"  # the models shipped with the package


def _cache_file(key: str) -> Path | None:
    folder = os.environ.get(CACHE_ENV)
    return Path(folder) / f"ssm-{key}.npz" if folder else None


def arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over a model's arrays (names, dtypes, shapes and bytes, in name order)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def read_model(path: Path, level: str) -> tuple[ShapeModel, list[str]] | None:
    """The model in ``path``, or None when it is missing, unreadable or its arrays do not match the
    digest it records (files written before digests were recorded are taken as read)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
            meta = json.loads(str(z["meta"]))
        if "digest" in meta and meta["digest"] != arrays_digest(arrays):
            return None
        return ShapeModel.from_arrays(level, list(meta["members"]), arrays), list(meta["notes"])
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        return None  # damaged: built again (and written over in the cache folder)


def write_model(path: Path, model: ShapeModel, notes: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    arrays = model.to_arrays()
    meta = json.dumps({"members": list(model.members), "notes": list(notes), "digest": arrays_digest(arrays)})
    np.savez_compressed(tmp, meta=np.array(meta), **arrays)
    os.replace(tmp, path)  # atomic: a reader sees the whole file or none


def _from_cache(level: str, key: str) -> tuple[ShapeModel, list[str]] | None:
    for path in (PACKAGED / f"ssm-{key}.npz", _cache_file(key)):
        if path is not None and (found := read_model(path, level)) is not None:
            return found
    return None


def _to_cache(key: str, model: ShapeModel, notes: list[str]) -> None:
    path = _cache_file(key)
    if path is not None:
        write_model(path, model, notes)


def level_key(pipeline: Pipeline, level: str) -> str:
    """The key of ``level``'s shape model under ``pipeline`` (what a build of it plans)."""
    p = params(pipeline)
    return key_for(p, atlas.inputs_for(p, pipeline.import_, level, DigestCache()))


def model_for(pipeline: Pipeline, level: str) -> ShapeModel:
    """``level``'s shape model under ``pipeline`` outside a build (``xspine-data segment``): the
    packaged or cached one when there is one, else built from the atlas (and cached)."""
    p = params(pipeline)
    inputs = atlas.inputs_for(p, pipeline.import_, level, DigestCache())
    return _cached_or_built(level, p, inputs, key_for(p, inputs))[0]


def _cached_or_built(level: str, params: SsmParams, inputs: dict, key: str) -> tuple[ShapeModel, list[str]]:
    """The model of ``key`` from the package or the machine's cache, else built from the atlas
    (and put in the cache); with the notes on atlas members left out."""
    cached = _from_cache(level, key)
    if cached is not None:
        return cached
    members, notes = atlas.members_for(params, inputs)
    if len(members) < params.min_members:
        why = f"{len(members)} usable atlas member(s) for {level}, need {params.min_members}"
        raise InputError(
            why + (f" ({'; '.join(notes)})" if notes else ""),
            subject=f"atlas {level}",
            file=None if params.is_phantom else params.atlas,
        )
    model = build_ssm(level, members, params.template_spacing_mm, params.variance_kept)
    _to_cache(key, model, notes)
    return model, notes


def package(pipeline: Pipeline, levels, folder: Path = PACKAGED) -> list[tuple[str, str, bool]]:
    """Write the shape models of ``levels`` under ``pipeline`` (a phantom atlas) into ``folder``, as
    the package ships them; a level whose file is there and reads back is kept. Returns (level,
    key, built) per level."""
    p = params(pipeline)
    if not p.is_phantom:
        raise InputError("only a phantom atlas's models ship with the package", file=p.atlas)
    out = []
    for level in levels:
        key = level_key(pipeline, level)
        path = Path(folder) / f"ssm-{key}.npz"
        built = read_model(path, level) is None
        if built:
            members, notes = atlas.members_for(p, atlas.inputs_for(p, pipeline.import_, level, DigestCache()))
            write_model(path, build_ssm(level, members, p.template_spacing_mm, p.variance_kept), notes)
        out.append((level, key, built))
    return out


def run(level: str, params: SsmParams, inputs: dict, key: str, store) -> dict[str, list[dict]]:
    model, notes = _cached_or_built(level, params, inputs, key)
    frame = (
        "vertebra frame: x right, y anterior, z superior, mm"
        if params.is_phantom
        else "frame of the first atlas member, world RAS+ mm"
    )
    attrs = {"level": level, "members": model.members, "landmarks": list(LANDMARKS), "frame": frame, "notes": notes}
    rows = [_row(level, key, params, model, notes)]
    store.write_object(
        NAME,
        key,
        {k: (v, None) for k, v in model.to_arrays().items()},
        attrs,
        {"version": VERSION, "params": params.to_dict(), "inputs": inputs, "rows": {"ssm": rows}},
    )
    return {"ssm": rows}


def load(store, key: str) -> ShapeModel:
    g = store.open_object(NAME, key)
    arrays = {
        k: np.asarray(g[k][...]) for k in ("mean", "faces", "mean_landmarks", "modes", "stdev", "registration_rmse")
    }
    return ShapeModel.from_arrays(g.attrs["level"], list(g.attrs["members"]), arrays)


def _row(level: str, key: str, params: SsmParams, model: ShapeModel, notes: list[str]) -> dict:
    var = model.stdev**2
    return {
        "level": level,
        "key": key,
        "atlas": params.atlas,
        "n_members": len(model.members),
        "members": model.members,
        "n_modes": int(len(var)),
        "mode_stdev_mm": [float(s / np.sqrt(model.n_vertices + len(LANDMARKS))) for s in model.stdev],
        "template_vertices": model.n_vertices,
        "registration_rmse_mm": float(np.mean(model.registration_rmse)),
        "registration_rmse_max_mm": float(np.max(model.registration_rmse)),
        "notes": "; ".join(notes),
    }
