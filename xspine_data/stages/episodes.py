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

import threading

import numpy as np

from ..config import EpisodeStageParams
from ..errors import InputError
from ..motion import (
    ACTION_NAMES,
    PHASES,
    center_initial_pose,
    encode_actions,
    expert_poses,
    frame,
    phase_steps,
    random_initial_pose,
)
from ..sim.carm import random_offsets
from ..sim.quantise import IMAGE_SCALE, quantise
from ..store.hashing import artifact_key

NAME = "episodes"
VERSION = "1"
TABLES = ("episodes",)
CHUNK_STEPS = 16  # time steps per images chunk (see the module docstring)

_VOLUME: dict = {}  # one subject's laid-out CT per worker process: consecutive units of a subject reuse it
_VOLUME_LOCK = threading.Lock()


def key_for(params: EpisodeStageParams, inputs: dict) -> str:
    return artifact_key(NAME, VERSION, params.to_dict(), inputs)


def episode_id(trajectory: str, repeat: int) -> str:
    return f"{trajectory}/{repeat}"


def _volume(store, subject: str, import_key: str):
    from ..scenes import load_volume

    with _VOLUME_LOCK:  # a Dask worker may run several tasks on threads of one process
        volume = _VOLUME.get(import_key)
        if volume is None:
            _VOLUME.clear()  # one subject's layout at a time (about 0.5 GiB for a real CT)
            volume = _VOLUME[import_key] = load_volume(store, subject, import_key)
    return volume


def run(payload: dict, params: EpisodeStageParams, inputs: dict, key: str, store) -> dict[str, list[dict]]:
    """payload: the trajectory's row (subject, dataset, level, side, trajectory, entry_mm,
    target_mm, direction) and ``sides``: side -> key, import_key, reason, direction of both pedicles."""
    from ..scenes import cameras, photons_per_view, vertebra_frame
    from ..sim.scene import Scene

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
    rng = np.random.default_rng(seed)
    offsets = random_offsets(rng, sim.carm)
    vf = vertebra_frame(store, subject, level, payload.get("sides"))
    axis = (target - entry) / np.linalg.norm(target - entry)
    final = frame(target, axis, vf.right)
    if ep.init == "random":
        initial, dist, angle = random_initial_pose(
            rng,
            entry,
            axis,
            vf.right,
            (ep.init_distance_min_mm, ep.init_distance_max_mm),
            (ep.init_angle_min_deg, ep.init_angle_max_deg),
            ep.init_cone_deg,
        )
    else:
        initial = center_initial_pose(vf.isocentre, vf.ap_beam, vf.right, ep.center_distance_mm)
        dist = float(np.linalg.norm(initial[:3, 3] - entry))
        angle = float(np.rad2deg(np.arccos(np.clip(initial[:3, 2] @ axis, -1.0, 1.0))))
    pivot = float(np.arccos(np.clip(initial[:3, 2] @ axis, -1.0, 1.0)))
    counts = phase_steps(
        float(np.linalg.norm(entry - initial[:3, 3])),
        pivot,
        float(np.linalg.norm(target - entry)),
        ep.steps,
        ep.min_phase_steps,
        ep.mm_per_rad,
    )
    poses, phase = expert_poses(initial, entry, final, counts)
    actions = encode_actions(poses, phase, side)

    cams = cameras(vf, sim, offsets, ep.views)
    scene = Scene(
        _volume(store, subject, inputs["import"]),
        cams,
        sim.spectrum(),
        sim.cannula,
        step_mm=sim.step_mm,
        photons=photons_per_view(cams, sim),
    )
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
    row = {
        **ids,
        "dataset": payload.get("dataset", ""),
        "steps": ep.steps,
        "image_px": int(h),
        "views": ",".join(names),
        "key": key,
        "plan_key": inputs["plan"],
        "import_key": inputs["import"],
        "split": "",
        "init": ep.init,
        "init_distance_mm": dist,
        "init_angle_deg": angle,
        "n_navigation": counts[0],
        "n_orientation": counts[1],
        "n_insertion": counts[2],
        **{f"{v}_{k}": _offset(offsets[v], k) for v in ("ap", "lat") for k in ("axis", "angle_deg", "shift_mm")},
    }
    import zarr

    chunk = (min(CHUNK_STEPS, ep.steps), len(names), h, w)
    arrays = {
        "images": (images, chunk, {"compressor": zarr.codecs.ZstdCodec(level=5)}),
        "actions": (actions, None),
        "poses": (poses, None),
        "phase": (phase, None),
        "final_pose": (final, None),
        "projections": (np.stack([cams[n].P for n in names]), None),
        "intrinsics": (np.stack([cams[n].K for n in names]), None),
        "extrinsics": (np.stack([cams[n].world_to_camera for n in names]), None),
    }
    attrs = {
        **ids,
        "entry_mm": entry.tolist(),
        "target_mm": target.tolist(),
        "offsets": offsets,
        "init": {"mode": ep.init, "distance_mm": dist, "angle_deg": angle},
        "phase_steps": dict(zip(PHASES, counts)),
        "phases": list(PHASES),
        "action_names": list(ACTION_NAMES),
        "views": names,
        "image_scale": IMAGE_SCALE,
        "image_units": "-ln(I/I0) = images / image_scale",
        "frame": "world RAS+ mm",
    }
    meta = {"version": VERSION, "params": params.to_dict(), "inputs": inputs, "rows": {"episodes": [row]}}
    store.write_object(NAME, key, arrays, attrs, meta)
    return {"episodes": [row]}


def _offset(o: dict, k: str):
    if k == "axis":
        return [float(x) for x in o["axis"]]
    if k == "angle_deg":
        return float(np.rad2deg(o["angle_rad"]))
    return [float(x) for x in o["shift_mm"]]
