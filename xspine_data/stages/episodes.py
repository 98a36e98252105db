"""Stage ``episodes`` (per accepted trajectory x repeat): bi-plane expert episodes.

Each unit draws, from a generator seeded by its key, the episode's view
offsets and the cannula's start, moves the cannula through navigation,
orientation and insertion (``xspine_data.motion``) and renders the views
at every step through the simulator (``xspine_data.scenes``).

Episode store (one Zarr group; time first). ``images`` are chunked 16 steps
at a time and compressed with plain zstd (level 5), whose window spans
consecutive frames: only the cannula changes between steps (98.7 % of the
pixels are identical), so on the real CT an episode takes about 1/15 of its
raw size, against 1/1.6 for per-frame Blosc chunks; reading one step decodes
its chunk (2 ms). The small arrays use Blosc zstd::

    images        (T, V, H, W) uint16   -ln(I/I0) x IMAGE_SCALE (4096: steps
                                        of 2.4e-4, up to 16), views in attrs
                                        ``views`` (AP, LAT, AP-crop, LAT-crop)
    actions       (T, 11) float64       motion.ACTION_NAMES; action t takes
                                        poses[t] to poses[t + 1]; the last stops
    poses         (T, 4, 4) float64     cannula -> world RAS+ mm (tip origin, +z shaft)
    phase         (T,) uint8            0 navigation, 1 orientation, 2 insertion
    final_pose    (4, 4) float64        the planned pose (tip at the target)
    projections   (V, 3, 4) float64     world mm -> pixels (u, v, 1) per view
    intrinsics    (V, 3, 3) float64     K per view
    extrinsics    (V, 4, 4) float64     world -> camera per view
    attrs: episode, subject, level, side, trajectory, repeat, seed,
        entry_mm, target_mm, offsets, init (mode, distance, angle), phase
        steps, views, image_scale, the stage params (sim included) and the
        plan / import keys: all that is needed to redraw or re-simulate it.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from ..config import EpisodeStageParams, Pipeline
from ..errors import InputError
from ..manifest import SubjectInput
from ..motion import (
    ACTION_NAMES,
    PHASES,
    encode_actions,
)
from ..sim.quantise import IMAGE_SCALE, quantise
from ..store.hashing import DigestCache, artifact_key
from ..store.tables import CAT, LEVEL, XYZ, table_schema
from .base import BuildPlan, Unit, mark_cached

NAME = "episodes"
VERSION = "1"

SCHEMAS = {
    "episodes": table_schema(
        "episodes",
        [
            ("episode", pa.string(), "id: subject/level/side/repeat"),
            ("subject", CAT, "subject id (the manifest's)"),
            ("dataset", CAT, "dataset name (the manifest's)"),
            ("level", LEVEL, "vertebral level, a categorical in anatomical order (C1-C7, T1-T12, T13, L1-L5, L6, S1)"),
            ("side", CAT, "left | right (patient)"),
            ("trajectory", pa.string(), "trajectory id: subject/level/side"),
            ("repeat", pa.int32(), "episode repeat index of the trajectory (0, 1, ...)"),
            ("seed", pa.uint64(), "of the episode's generator (from its key)"),
            ("steps", pa.int32(), "T"),
            ("image_px", pa.int32(), "image size, pixels (square)"),
            ("views", pa.string(), "comma-separated, the order of images' second axis"),
            ("key", pa.string(), "the episode object"),
            ("plan_key", pa.string(), "key of the vertebra's plan object"),
            ("import_key", pa.string(), "key of the subject's import object"),
            ("split", CAT, 'train | val | test, set by the splits stage ("" before it)'),
            ("init", CAT, "random | center"),
            ("init_distance_mm", pa.float64(), "start tip -> planned entry"),
            ("init_angle_deg", pa.float64(), "start shaft vs planned axis"),
            ("n_navigation", pa.int32(), "moves per phase"),
            ("n_orientation", pa.int32(), "moves of the orientation phase"),
            ("n_insertion", pa.int32(), "moves of the insertion phase"),
            ("ap_axis", XYZ, "view offsets: rotation axis (unit), angle, isocentre shift (mm)"),
            ("ap_angle_deg", pa.float64(), "AP view rotation offset, degrees"),
            ("ap_shift_mm", XYZ, "AP view isocentre shift, mm"),
            ("lat_axis", XYZ, "LAT view rotation axis (unit)"),
            ("lat_angle_deg", pa.float64(), "LAT view rotation offset, degrees"),
            ("lat_shift_mm", XYZ, "LAT view isocentre shift, mm"),
            ("stale", pa.bool_(), "kept from an earlier build because this one failed for its subject"),
        ],
        "one row per episode (stage episodes)",
    ),
}

CHUNK_STEPS = 16  # time steps per images chunk (see the module docstring)

_VOLUMES = None  # episode_scene.Volumes, made on first use: one subject's CT per worker process


def key_for(params: EpisodeStageParams, inputs: dict) -> str:
    return artifact_key(NAME, VERSION, params.to_dict(), inputs)


def params(pipeline: Pipeline) -> EpisodeStageParams:
    return pipeline.episode_stage


def plan_units(plan: BuildPlan, store, cache: DigestCache) -> None:
    """``repeats`` units per accepted trajectory of the vertebrae planned so far."""
    p = params(plan.pipeline)
    waiting = plan.pending.get(NAME, 0)
    for pu in plan.of("plan"):
        if pu.rows is None or pu.status == "failed":
            waiting += pu.status == "build"
            continue
        sides = pedicle_sides(pu.rows["trajectories"])
        for row in pu.rows["trajectories"]:
            if not row["accepted"]:
                continue
            payload = {
                k: row[k] for k in ("subject", "level", "side", "trajectory", "entry_mm", "target_mm", "direction")
            }
            payload["dataset"] = pu.payload.dataset if isinstance(pu.payload, SubjectInput) else row["dataset"]
            payload["sides"] = sides  # both pedicles' axes aim the views
            for r in range(p.episodes.repeats):
                u = Unit(NAME, pu.subject, pu.level, f"{row['side']}/{r}", payload=payload)
                u.inputs = {"trajectory": row["trajectory"], "plan": pu.key, "import": row["import_key"], "repeat": r}
                u.key = key_for(p, u.inputs)
                mark_cached(u, store)
                plan.units.append(u)
    if waiting:
        plan.pending[NAME] = waiting


def pedicle_sides(rows: list[dict]) -> dict:
    """side -> key, import_key, reason, direction of a vertebra's ``trajectories`` rows: what
    ``scenes.vertebra_frame`` aims the views with (both pedicles' axes)."""
    return {r["side"]: {k: r[k] for k in ("key", "import_key", "reason", "direction")} for r in rows}


def episode_id(trajectory: str, repeat: int) -> str:
    return f"{trajectory}/{repeat}"


def run(payload: dict, params: EpisodeStageParams, inputs: dict, key: str, store) -> dict[str, list[dict]]:
    """payload: the trajectory's row (subject, dataset, level, side, trajectory, entry_mm,
    target_mm, direction) and ``sides``: side -> key, import_key, reason, direction of both pedicles."""
    from ..episode_scene import Target, Volumes, draw_start, episode_scene, expert_motion  # imports numba: lazily
    from ..scenes import vertebra_frame

    ep, sim = params.episodes, params.sim
    subject, level, side = payload["subject"], payload["level"], payload["side"]
    entry, target = np.asarray(payload["entry_mm"], float), np.asarray(payload["target_mm"], float)
    if not (np.all(np.isfinite(entry)) and np.all(np.isfinite(target))) or np.linalg.norm(target - entry) < 1.0:
        raise InputError(
            f"trajectory {payload['trajectory']} has no usable entry and target",
            subject=subject,
            file=store.table_path("trajectories"),
        )
    seed = int(key[:16], 16)
    vf = vertebra_frame(store, subject, level, payload.get("sides"))
    tgt = Target.of(payload, vf)
    start = draw_start(np.random.default_rng(seed), tgt, sim, ep, ep.init)
    offsets = start.offsets
    motion = expert_motion(start.pose, tgt, ep)
    poses, phase, counts, final = motion.poses, motion.phase, motion.counts, motion.final
    actions = encode_actions(poses, phase, side)
    global _VOLUMES
    _VOLUMES = _VOLUMES or Volumes()
    scene = episode_scene(vf, _VOLUMES.get(store, subject, inputs["import"]), sim, ep.views, offsets)
    cams = scene.cameras
    noise = np.random.default_rng([seed, 1])  # its own stream: noise on or off leaves the motion unchanged
    h = w = sim.image_px if ep.views[0] in ("ap", "lat") else sim.crop_px
    images = np.empty((ep.steps, len(ep.views), h, w), np.uint16)
    for t, pose in enumerate(poses):
        frames = scene.render(pose, noise)
        for v, name in enumerate(ep.views):
            images[t, v] = quantise(frames[name])
    names = list(cams)
    ids = {  # in the table row and the object's attrs (not dataset: it is not in the key)
        "episode": episode_id(payload["trajectory"], inputs["repeat"]),
        "subject": subject,
        "level": level,
        "side": side,
        "trajectory": payload["trajectory"],
        "repeat": int(inputs["repeat"]),
        "seed": seed,
    }
    row = episode_row(ids, payload, key, inputs, names, ep.steps, int(h), ep.init, start, **dict(zip(_COUNTS, counts)))
    chunk = (min(CHUNK_STEPS, ep.steps), len(names), h, w)
    arrays = {
        "images": (images, chunk, {"codec": "frames"}),  # store.codecs: zstd whose window spans frames
        "actions": (actions, None),
        "poses": (poses, None),
        "phase": (phase, None),
        "final_pose": (final, None),
        **camera_arrays(cams, names),
    }
    attrs = episode_attrs(ids, entry, target, start, ep.init, names, phase_steps=dict(zip(PHASES, counts)))
    meta = {"version": VERSION, "params": params.to_dict(), "inputs": inputs, "rows": {"episodes": [row]}}
    store.write_object(NAME, key, arrays, attrs, meta)
    return {"episodes": [row]}


_COUNTS = ("n_navigation", "n_orientation", "n_insertion")


def episode_row(ids: dict, payload: dict, key: str, inputs: dict, names: list, steps: int, image_px: int, init: str,
                start, **middle) -> dict:  # fmt: skip
    """The table row every episode object has, expert or correction (``middle``: a stage's own
    columns, between the start and the view offsets)."""
    return {
        **ids,
        "dataset": payload.get("dataset", ""),
        "steps": steps,
        "image_px": image_px,
        "views": ",".join(names),
        "key": key,
        "plan_key": inputs["plan"],
        "import_key": inputs["import"],
        "split": payload.get("split") or "",
        "init": init,
        "init_distance_mm": start.distance_mm,
        "init_angle_deg": start.angle_deg,
        **middle,
        **{f"{v}_{k}": _offset(start.offsets[v], k) for v in ("ap", "lat") for k in ("axis", "angle_deg", "shift_mm")},
    }


def camera_arrays(cams: dict, names: list) -> dict:
    """Each view's projection matrix, intrinsics and extrinsics, in ``names`` order."""
    return {
        "projections": (np.stack([cams[n].P for n in names]), None),
        "intrinsics": (np.stack([cams[n].K for n in names]), None),
        "extrinsics": (np.stack([cams[n].world_to_camera for n in names]), None),
    }


def episode_attrs(ids: dict, entry, target, start, init: str, names: list, **middle) -> dict:
    """The attrs every episode object has (``middle``: a stage's own, after the start)."""
    return {
        **ids,
        "entry_mm": np.asarray(entry, float).tolist(),
        "target_mm": np.asarray(target, float).tolist(),
        "offsets": start.offsets,
        "init": {"mode": init, "distance_mm": start.distance_mm, "angle_deg": start.angle_deg},
        **middle,
        "phases": list(PHASES),
        "action_names": list(ACTION_NAMES),
        "views": names,
        "image_scale": IMAGE_SCALE,
        "image_units": "-ln(I/I0) = images / image_scale",
        "frame": "world RAS+ mm",
    }


def _offset(o: dict, k: str):
    if k == "axis":
        return [float(x) for x in o["axis"]]
    if k == "angle_deg":
        return float(np.rad2deg(o["angle_rad"]))
    return [float(x) for x in o["shift_mm"]]
