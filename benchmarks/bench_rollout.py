"""Rollout step time on the real CT: simulator + policy per step, rollouts per hour (issue 7).

For 128 and 256 px views: one closed-loop rollout of the real CT's T8 left
trajectory (T = 200, query every step, temporal ensembling) with the
scripted expert (the simulator's share alone) and with untrained ACT
models of both configs (the cost of a trained one is the same), through
``xspine_model.evaluation.rollout`` on the plan store ``bench_plan.py`` writes. Target:
<= 50 ms per step at 128 px (the study: ~150 ms per chunk on a GPU).

    python benchmarks/bench_rollout.py [--store benchmarks/out/plan-store]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from xspine_data.config import load_pipeline
from xspine_data.episode_scene import Target, draw_start, episode_scene
from xspine_data.scenes import load_volume, vertebra_frame
from xspine_data.store import Store
from xspine_model.config import load_config
from xspine_model.datasets.windows import Stats
from xspine_model.evaluation.rollout import ExpertPolicy, rollout
from xspine_model.policies.act import ACT
from xspine_model.training import checkpoint

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="benchmarks/out/plan-store")
    ap.add_argument("--trajectory", default="cxr/T8/left")
    ap.add_argument("--out", default="benchmarks/out/rollout.json")
    args = ap.parse_args()
    st = Store(args.store)
    rows = {r["trajectory"]: r for r in st.read_table("trajectories").to_pylist()}
    r = rows[args.trajectory]
    sides = {x["side"]: x for x in rows.values() if x["subject"] == r["subject"] and x["level"] == r["level"]}
    vf = vertebra_frame(st, r["subject"], r["level"], sides)
    vol = load_volume(st, r["subject"], r["import_key"])
    p = load_pipeline()
    tgt = Target.of(r, vf)
    out = {"threads": torch.get_num_threads(), "steps": p.episodes.steps}
    stats = Stats(tuple([0.0] * 11), tuple([1.0] * 11), 3.0, 1.5)
    with tempfile.TemporaryDirectory() as tmp:
        policies = {"expert": ExpertPolicy()}
        for name in ("act-tiny", "act-paper"):
            torch.manual_seed(0)
            path = Path(tmp) / f"{name}.safetensors"
            checkpoint.save(path, ACT(load_config(REPO / "pipelines" / f"{name}.toml").model), stats, "untrained")
            policies[name] = checkpoint.load(path)[0]
        for px in (128, 256):
            sim = dataclasses.replace(p.sim, image_px=px, crop_px=px)
            for name, pol in policies.items():
                rng = np.random.default_rng(0)
                start = draw_start(rng, tgt, sim, p.episodes, "random")
                t = time.perf_counter()
                scene = episode_scene(vf, vol, sim, p.episodes.views, start.offsets)
                setup = time.perf_counter() - t
                if hasattr(pol, "script"):  # the expert is scripted from the plan
                    pol.script(start.pose, tgt, p.episodes, np.random.default_rng(1))
                t = time.perf_counter()
                res = rollout(scene, p.episodes.views, pol, start.pose, tgt, p.episodes.steps, level=r["level"])
                dt = time.perf_counter() - t
                step_ms = 1000 * dt / res.steps
                out[f"{name}@{px}"] = {
                    "scene_setup_s": setup,
                    "steps": res.steps,
                    "step_ms": step_ms,
                    "rollouts_per_hour": 3600 / (setup + dt * p.episodes.steps / res.steps),
                }
                print(name, px, out[f"{name}@{px}"], flush=True)
    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
