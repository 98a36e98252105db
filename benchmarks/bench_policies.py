"""Training samples/s and rollout ms/step of every policy kind, with the thread settings used.

For each config (default: the landmark policy and ACT's cohort recipe) on
an episode store (default: the cohort store, ``pipelines/cohort.toml``):

- **training**: optimiser steps on the kind's own training windows
  (``dataset`` of the kind, batches from a DataLoader with the config's
  workers, the kind's loss, backward, AdamW), after 3 warm-up steps;
- **rollout**: one closed-loop rollout of an untrained policy of the kind
  (a trained one costs the same) on the store's first test trajectory, per
  step: render the views, query the policy, apply the action; beside the
  scripted expert (the simulator's share alone).

Threads per process come from ``XSPINE_THREADS`` (``xspine_data.threads``;
1 unless set), and are printed with the figures.

    XSPINE_THREADS=2 python benchmarks/bench_policies.py --store STORE [--config C ...]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from xspine_data.dataset import Episodes
from xspine_data.episode_scene import Target, draw_start, episode_scene
from xspine_data.scenes import load_volume, vertebra_frame
from xspine_data.store import Store
from xspine_data.threads import cap_threads
from xspine_model.config import load_config
from xspine_model.evaluation.evaluate import store_settings
from xspine_model.evaluation.rollout import ExpertPolicy, rollout
from xspine_model.policies import build, kind_module

REPO = Path(__file__).resolve().parents[1]


def train_rate(store: str, cfg, steps: int) -> float:
    kind = kind_module(cfg.model.kind)
    eps = Episodes(store, split="train")
    stats = kind.train_stats(eps, cfg)
    ds = kind.dataset(store, "train", cfg, stats, steps * cfg.train.batch + 3 * cfg.train.batch, 0, eps.ids)
    loader = torch.utils.data.DataLoader(
        ds,
        batch_size=cfg.train.batch,
        num_workers=cfg.train.workers,
        multiprocessing_context="spawn" if cfg.train.workers else None,
    )
    torch.manual_seed(0)
    model = build(cfg.model, stats)
    opt = torch.optim.AdamW(model.parameter_groups(cfg.train))
    model.train()
    t0, n = None, 0
    for i, batch in enumerate(loader):
        if i == 3:
            t0 = time.perf_counter()
        loss, _ = model.loss(batch, cfg.train)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if t0 is not None:
            n += len(batch["side"])
    return n / (time.perf_counter() - t0), model, stats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="xspine-store-cohort")
    ap.add_argument("--config", action="append", default=None)
    ap.add_argument("--steps", type=int, default=30, help="Timed training steps per config.")
    ap.add_argument("--out", default="benchmarks/out/policies.json")
    args = ap.parse_args()
    threads = cap_threads()
    configs = args.config or [str(REPO / "pipelines" / "landmarks.toml"), str(REPO / "pipelines" / "act-cohort.toml")]
    st = Store(args.store)
    sim, ep = store_settings(st)
    rows = [r for r in st.read_table("trajectories").to_pylist() if r["accepted"] and r.get("split") == "test"]
    r = rows[0]
    sides = {
        x["side"]: x
        for x in st.read_table("trajectories").to_pylist()
        if x["subject"] == r["subject"] and x["level"] == r["level"]
    }
    vf = vertebra_frame(st, r["subject"], r["level"], sides)
    vol = load_volume(st, r["subject"], r["import_key"])
    tgt = Target.of(r, vf)
    out = {
        "threads_per_process": threads,
        "torch_threads": torch.get_num_threads(),
        "image_px": sim.image_px,
        "steps": ep.steps,
        "trajectory": r["trajectory"],
    }
    policies = {"expert": (ExpertPolicy(), None)}
    for path in configs:
        cfg = load_config(path)
        rate, model, _ = train_rate(args.store, cfg, args.steps)
        model.eval()
        policies[cfg.name] = (model, rate)
    for name, (pol, rate) in policies.items():
        rng = np.random.default_rng(0)
        start = draw_start(rng, tgt, sim, ep, ep.init)
        views = tuple(getattr(pol, "views", ep.views))
        scene = episode_scene(vf, vol, sim, views, start.offsets)
        if hasattr(pol, "script"):
            pol.script(start.pose, tgt, ep, np.random.default_rng(1))
        t = time.perf_counter()
        res = rollout(scene, views, pol, start.pose, tgt, ep.steps, level=r["level"])
        step_ms = 1000 * (time.perf_counter() - t) / max(res.steps, 1)
        out[name] = {"train_samples_per_s": rate, "rollout_step_ms": step_ms, "rollout_steps": res.steps}
        print(name, out[name], flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
