"""How far a landmark run's detections, triangulated as ACT's geometry token triangulates them,
put each landmark from where it is, per frame and averaged over the episode (ACT's memory).

On seeded random episodes of one split, the frozen detector of a landmark run reads every frame
(through ACT's backbone cache, ``policies.act.cache``, built for the episodes it lacks); each
frame's landmarks are triangulated by ``policies.act.geometry`` through the episode's matrices
and compared with the true points (the stored pose and plan, ``Episode.landmark_points``). Per
episode: the median error over its frames of the tip, the shaft point, the entry and the target,
and the error of the running entry and target (``policies.act.memory``) at its last step. The
table is the median over episodes. A landmark whose memory error is not below its single-frame
error has an error that does not average out (a bias of the detector on that anatomy). The
memory's planned axis (target minus entry) at the last step against the true one, in degrees,
is the floor under the angle a policy reading it can reach; ``by_level`` averages the memory's
errors per vertebral level (a level whose anatomy the detector reads with a bias stands out).

And what the frame gives while navigating: the angle between the geometry token's unit direction
to the entry (in the cannula's frame it builds) and the expert's stored step, over each
episode's navigation steps, from the detections with and without the shaft point on its ray
(``geometry_shaft_ray``) and from the true pixels without and with it ("_nav_deg": the episode's median;
"_nav_within5": its share of steps within 5 deg; the summary gives their medians and means).

    XSPINE_THREADS=2 python benchmarks/bench_memory.py --store STORE --landmarks runs/landmarks \\
        --split val --episodes 24 --out benchmarks/out/memory-STORE.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from xspine_data.dataset import Episodes
from xspine_data.motion import NAVIGATION
from xspine_data.threads import cap_threads
from xspine_model.policies.act import cache, geometry
from xspine_model.policies.act.backbone import LandmarkBackbone, describe, load_weights
from xspine_model.policies.act.memory import frame_estimates, running
from xspine_model.policies.landmarks import Stats as LandmarkStats
from xspine_model.policies.landmarks.config import ENTRY, SHAFT, TARGET, TIP


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--landmarks", required=True, help="a trained landmark run (folder or checkpoint)")
    ap.add_argument("--split", default="val")
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    cap_threads()
    info = describe(args.landmarks, tuple(_views(args.landmarks)))
    detector = LandmarkBackbone(info, tuple(info["model"]["views"]), frozen=True)
    load_weights(detector, info)
    lm_stats = LandmarkStats.from_dict(info["stats"])
    stats = _CacheStats(info, lm_stats.image_mean, lm_stats.image_std)
    eps = Episodes(args.store, split=args.split)
    rng = np.random.default_rng(args.seed)
    ids = sorted(rng.choice(eps.ids, min(args.episodes, len(eps)), replace=False).tolist())
    root = cache.build(detector, stats, eps, ids, progress=True)
    names = ("tip", "shaft", "entry", "target")
    rows = []
    for eid in ids:
        ep = eps.open(eid)
        views = tuple(info["model"]["views"])
        got = cache.Reader(root, {eid: eps.rows[eid]["key"]}, views, info["sha256"], memory=False).get(eid, None)
        sel = [ep.views.index(v) for v in views]
        P = torch.from_numpy(ep.projections[sel]).expand(ep.steps, -1, -1, -1)
        uv, vis = torch.from_numpy(got["uv"]), torch.from_numpy(got["vis"])
        _, pts, _, _ = geometry.landmarks(uv, vis, P)
        held = running(*frame_estimates(uv, vis, P)).numpy()
        truth = np.stack([ep.landmark_points(t, detector.cfg.shaft_mm) for t in range(ep.steps)])
        err = np.linalg.norm(pts.numpy() - truth, axis=-1)  # (T, 4)
        last = np.linalg.norm(held[-1] - truth[-1, [ENTRY, TARGET]], axis=-1)
        row = {
            "episode": eid,
            "level": eps.rows[eid]["level"],
            **{f"{n}_mm": float(np.median(err[:, k])) for n, k in zip(names, (TIP, SHAFT, ENTRY, TARGET))},
        }
        row.update({"memory_entry_mm": float(last[0]), "memory_target_mm": float(last[1])})
        axis, true_axis = held[-1, 1] - held[-1, 0], truth[-1, TARGET] - truth[-1, ENTRY]
        cos = axis @ true_axis / (np.linalg.norm(axis) * np.linalg.norm(true_axis))
        row["memory_axis_deg"] = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        row.update(_navigation(ep, sel, views, uv, vis, P, detector.cfg.shaft_mm))
        rows.append(row)
        print(" ".join(f"{k} {v:.2f}" if isinstance(v, float) else str(v) for k, v in row.items()), flush=True)
    keys = [k for k in rows[0] if k not in ("episode", "level")]
    memory = ("memory_entry_mm", "memory_target_mm", "memory_axis_deg")
    levels = sorted({r["level"] for r in rows})
    by_level = {lv: {"episodes": sum(r["level"] == lv for r in rows),
                     **{k: round(float(np.mean([r[k] for r in rows if r["level"] == lv])), 3) for k in memory}}
                for lv in levels}  # fmt: skip
    summary = {"store": args.store, "split": args.split, "episodes": len(rows),
               "median": {k: round(float(np.nanmedian([r[k] for r in rows])), 3) for k in keys},
               "mean": {k: round(float(np.nanmean([r[k] for r in rows])), 3)
                        for k in keys if "within" in k or k in memory},
               "by_level": by_level, "rows": rows}  # fmt: skip
    print("median over episodes:", summary["median"])
    print("mean over episodes:", summary["mean"])
    for lv, d in by_level.items():
        print(f"{lv}: " + " ".join(f"{k} {v}" for k, v in d.items()))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(summary, indent=1))
    return summary


def _navigation(ep, sel, views, uv, vis, P, shaft_mm: float) -> dict:
    """The direction to the entry in the frame the geometry token builds against the expert's step,
    over the episode's navigation steps (module docstring)."""
    step = ep.actions[:, 0:3]
    nav = np.flatnonzero((ep.phase == NAVIGATION) & (np.linalg.norm(step, axis=1) > 0.5))
    names = ("frame", "frame_ray", "true", "true_ray")
    if not len(nav):
        return {f"{n}_{k}": float("nan") for n in names for k in ("nav_deg", "nav_within5")}
    lat = next(i for i, v in enumerate(views) if v.startswith("lat"))
    true_uv, true_vis = zip(*(ep.landmarks(t, shaft_mm) for t in nav))
    truth = torch.from_numpy(np.stack(true_uv)[:, sel]), torch.from_numpy(np.stack(true_vis)[:, sel].astype(np.float64))
    detected = uv[nav], vis[nav]
    out = {}
    for name, (u, v), ray in zip(names, (detected, detected, truth, truth), (False, True, False, True)):
        first = geometry.GEOMETRY_FEATURES  # the unit direction to the entry (``directions``)
        d = geometry.features(u, v, P[nav], lat, shaft_mm, None, True, ray)[:, first : first + 3].double().numpy()
        cos = (d * step[nav]).sum(1) / np.linalg.norm(step[nav], axis=1)
        deg = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        out.update({f"{name}_nav_deg": float(np.median(deg)), f"{name}_nav_within5": float((deg < 5.0).mean())})
    return out


def _views(run: str) -> list[str]:
    """The landmark run's own views (``describe`` checks a requested subset against them)."""
    from xspine_model.policies.act.backbone import checkpoint_path
    from xspine_model.training import checkpoint

    return list(checkpoint.load(checkpoint_path(run))[0].cfg.views)


class _CacheStats:
    """What ``cache.build`` reads of ACT's statistics: the backbone's record and its image scaling."""

    def __init__(self, info: dict, mean: float, std: float):
        self.backbone, self.image_mean, self.image_std = info, mean, std

    def normalise_images(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.image_mean) / self.image_std).astype(np.float32)


if __name__ == "__main__":
    main()
