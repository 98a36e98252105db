"""``xspine-model run-xray``: check every input, roll the policy out on the images with the cannula
drawn in, grade it when a registered plan exists, and write the outputs (the module docstring of
``xspine_model.xray`` says what each input and output is)."""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

from xspine_data.config import SimParams
from xspine_data.errors import ConfigError, InputError

from .images import XrayImage, check_level_in_view, load_images
from .views import ImageScene, overlay_scene, policy_views

#: half the side of the cube the crops frame when no mesh is registered (a vertebra's size)
CUBE_HALF_MM = 20.0


def run_xray(
    run: str,
    images: list[str],
    matrices: list[str],
    level: str,
    side: str,
    out: str,
    *,
    store: str | None = None,
    subject: str | None = None,
    centre: tuple[float, float, float] | None = None,
    start_pose: str | None = None,
    log: str = "intensity",
    i0: float | None = None,
    scale: float = 4096.0,
    seed: int = 0,
    repeat: int = 0,
    init: str | None = None,
    max_steps: int | None = None,
    policy_spec: str | None = None,
    gif: bool = True,
    shots: int | None = None,
    shot_mode: str = "every",
) -> dict:
    """Check every input, roll the policy out on the images, write ``out`` (see the module docstring);
    returns the result row (graded when a plan exists). ``shots``, ``shot_mode``: as ``evaluate``'s (a
    shot re-renders the cannula into the static images; 1 shot with check shots plans the whole
    pedicle from the first pair, the study's "two initial views")."""
    from xspine_data.episode_scene import Target, draw_start
    from xspine_data.scenes import vertebra_frame
    from xspine_data.store import Store

    from ..evaluation.evaluate import _seed, isthmus_of, make_policy, store_settings, vertebra_grading
    from ..evaluation.grading import grade
    from ..evaluation.rollout import rollout

    if side not in ("left", "right"):
        raise ConfigError(f"Expected side left or right. Got {side!r} instead.", option="side")
    policy = make_policy(policy_spec, run, shot_mode)
    if store is None:
        raise ConfigError(
            "run-xray needs --store: the store the policy was trained on (its [sim] settings).", option="store"
        )
    st = Store(store)
    sim, ep = store_settings(st)
    row, tgt, vf = None, None, None
    if subject is not None:
        t = st.read_table("trajectories")
        rows = [
            r for r in (t.to_pylist() if t is not None else []) if r["subject"] == subject and str(r["level"]) == level
        ]
        if not rows:
            raise InputError(
                f"no planned {level} of subject {subject} in the store", file=st.table_path("trajectories")
            )
        by_side = {r["side"]: r for r in rows}
        row = by_side.get(side)
        if row is None or not row["accepted"]:
            raise InputError(
                f"{subject}/{level}/{side} has no accepted plan to grade against", file=st.table_path("trajectories")
            )
        vf = vertebra_frame(st, subject, level, by_side)
        tgt = Target.of(row, vf)
        centre_mm, points = vf.isocentre, vf.points
    elif centre is not None:
        centre_mm = np.asarray(centre, float)
        points = centre_mm + CUBE_HALF_MM * np.array(
            [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float
        )
    else:
        raise ConfigError("Expected --subject (a registered, planned CT) or --centre X,Y,Z.", option="centre")
    if policy_spec in ("expert",) or (policy_spec or "").startswith("noisy-expert"):
        if tgt is None:
            raise ConfigError("The reference policies follow the plan: give --subject.", option="policy")
    xs = load_images(images, matrices, log, i0, scale)
    check_level_in_view(xs, centre_mm, level)
    views = tuple(policy.views) if hasattr(policy, "views") else ep.views
    scene = ImageScene(policy_views(xs, views, sim, centre_mm, points), sim.spectrum(), sim.cannula)
    if start_pose is not None:
        start = _read_pose(start_pose)
        case_seed = None
    elif tgt is not None:
        case_seed = _seed(seed, row["trajectory"], repeat)
        start = draw_start(np.random.default_rng(case_seed), tgt, sim, ep, init or ep.init).pose
    else:
        raise ConfigError(
            "Without a plan the start must be given: --start-pose FILE (a 4 x 4 JSON).", option="start-pose"
        )
    if hasattr(policy, "script"):
        policy.script(start, tgt, ep, np.random.default_rng([case_seed or 0, 1]))
    steps = max_steps if max_steps is not None else (3 * ep.steps) // 2
    t0 = time.perf_counter()
    res = rollout(scene, views, policy, start, tgt, steps, side=side, level=level, shots=shots)
    seconds = time.perf_counter() - t0
    result = {
        "run": Path(run).name if run else policy.name,
        "policy": policy.name,
        "checkpoint_digest": getattr(policy, "meta", {}).get("dataset_digest", ""),
        "images": [str(p) for p in images],
        "image_digests": [_sha256(p) for p in images],
        "matrices": [str(p) for p in matrices],
        "level": level,
        "side": side,
        "subject": subject or "",
        "trajectory": row["trajectory"] if row else "",
        "seed": case_seed if case_seed is not None else -1,
        "repeat": repeat,
        "steps": res.steps,
        "max_steps": steps,
        "phase_reached": res.phase,
        "post_insertion_updates": res.post_insertion_updates,
        "shots": res.shots,
        "max_shots": shots or 0,
        "out_of_shots": res.out_of_shots,
        "seconds": seconds,
        "graded": row is not None,
    }
    if row is not None:
        surface, vpose, plan = vertebra_grading(st, row)
        g = grade(surface, res.final_pose, side, vpose, tgt.entry, tgt.target, isthmus=isthmus_of(row, plan))
        result.update({**g.to_row(), "reached_depth": res.reached_depth})  # eval's grading columns
    _write_outputs(Path(out), res.poses, result, xs, sim, gif)
    return result


def _read_pose(path: str) -> np.ndarray:
    try:
        pose = np.asarray(json.loads(Path(path).read_text()), float)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read the start pose ({type(e).__name__}: {e})", file=path) from None
    if pose.shape != (4, 4) or not np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6):
        raise InputError("expected a 4 x 4 rigid pose (cannula -> world, tip origin, +z along the shaft)", file=path)
    return pose


def _sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def steps_table(poses: np.ndarray):
    """One row per pose: step, tip (mm), rotation quaternion (qx, qy, qz, qw; qw >= 0), the 4 x 4 pose."""
    import pyarrow as pa

    from xspine_data.export.lerobot import state_of  # the export's pose state: tip + quaternion

    state = state_of(poses)
    return pa.table(
        {
            "step": pa.array(np.arange(len(poses)), pa.int32()),
            "tip_mm": pa.FixedSizeListArray.from_arrays(pa.array(state[:, :3].ravel()), 3),
            "quaternion": pa.FixedSizeListArray.from_arrays(pa.array(state[:, 3:].ravel()), 4),
            "pose": pa.FixedSizeListArray.from_arrays(pa.array(poses.reshape(-1)), 16),
        }
    )


def _write_outputs(out: Path, poses: np.ndarray, result: dict, xs: list[XrayImage], sim: SimParams, gif: bool) -> None:
    """steps.parquet, poses.npy, result.json, overlay.png (last step) and overlay.gif: written under
    temporary names, then renamed, so a failure leaves no partial file."""
    import pyarrow.parquet as pq
    from PIL import Image

    from xspine_data.sim.postprocess import to_display

    out.mkdir(parents=True, exist_ok=True)
    names = ["steps.parquet", "poses.npy", "overlay.png", "result.json"] + (["overlay.gif"] if gif else [])
    try:
        pq.write_table(steps_table(poses), _tmp(out / "steps.parquet"))
        with open(_tmp(out / "poses.npy"), "wb") as f:
            np.save(f, poses, allow_pickle=False)
        scene = overlay_scene(xs, sim.spectrum(), sim.cannula)
        windows = {n: tuple(np.percentile(scene.anatomy(n), [1.0, 99.5])) for n in scene.cameras}

        def frame(pose):
            imgs = scene.render(pose)
            h = max(i.shape[0] for i in imgs.values())
            tiles = [np.pad(to_display(imgs[n], windows[n]), ((0, h - imgs[n].shape[0]), (0, 4))) for n in imgs]
            return Image.fromarray(np.concatenate(tiles, axis=1))

        last = frame(poses[-1])
        last.save(_tmp(out / "overlay.png"), format="PNG")
        if gif:
            frames = [frame(p) for p in poses[: -1 : max(1, len(poses) // 120)]] + [last]
            frames[0].save(
                _tmp(out / "overlay.gif"), format="GIF", save_all=True, append_images=frames[1:], duration=80, loop=0
            )
        _tmp(out / "result.json").write_text(json.dumps(result, indent=1, default=float))
    except BaseException:
        for n in names:
            _tmp(out / n).unlink(missing_ok=True)
        raise
    for n in names:
        os.replace(_tmp(out / n), out / n)


def _tmp(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")
