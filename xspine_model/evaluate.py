"""``xspine-model eval``: roll a policy out on a split's planned trajectories and grade it.

One rollout per accepted trajectory (x ``repeats``) of the split's subjects.
The imaging and motion settings are those the store's episodes were built
with (their ``[sim]`` and ``[episodes]`` params), so a policy is evaluated
in the world it was trained in. Each rollout's generator is seeded from
(seed, trajectory, repeat): its view offsets and start do not depend on the
policy, so policies are compared on identical cases.

The table (DESIGN.md "Evaluation table"), one row per rollout: run,
checkpoint digest, policy, split, subject, dataset, level, side,
trajectory, repeat, init, inputs (views), seed, grade, acceptable,
breach_mm, breach direction, extra_pedicular, inserted, entry_mm,
angle_deg, depth_mm, steps, post-insertion updates, reached_depth.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from xspine_data.config import EpisodeParams, SimParams, load_pipeline
from xspine_data.errors import InputError
from xspine_data.geometry.corridor import BoneSurface
from xspine_data.scenes import cameras, load_volume, photons_per_view, vertebra_frame
from xspine_data.sim.carm import random_offsets
from xspine_data.sim.scene import Scene
from xspine_data.store import Store

from .grading import grade
from .rollout import ActPolicy, ExpertPolicy, NoisyExpert, Target, initial_pose, rollout


def make_policy(spec: str, run: str | None):
    if spec == "expert":
        return ExpertPolicy()
    if spec.startswith("noisy-expert:"):
        try:
            k = float(spec.split(":", 1)[1])
        except ValueError:
            raise InputError(f"expected --policy noisy-expert:K with K in mm. Got {spec!r}") from None
        return NoisyExpert(k)
    if spec == "act":
        if not run:
            raise InputError("--policy act needs a RUN folder or checkpoint")
        p = Path(run)
        return ActPolicy(str(p / "checkpoints" / "best.safetensors") if p.is_dir() else str(p))
    raise InputError(f"expected --policy act, expert or noisy-expert:K. Got {spec!r}")


def store_settings(store: Store) -> tuple[SimParams, EpisodeParams]:
    """The [sim] and [episodes] params the store's episodes were built with (else the defaults)."""
    t = store.read_table("episodes")
    if t is not None and t.num_rows:
        meta = store.read_meta("episodes", t.column("key")[0].as_py())
        p = meta["params"]
        return SimParams(**p["sim"]), EpisodeParams(**{**p["episodes"], "views": tuple(p["episodes"]["views"])})
    d = load_pipeline()
    return d.sim, d.episodes


def _seed(seed: int, trajectory: str, repeat: int) -> int:
    return int(hashlib.sha256(f"{seed}/{trajectory}/{repeat}".encode()).hexdigest()[:16], 16)


def evaluate(store_root: str, policy_spec: str, split: str = "test", init: str | None = None, run: str | None = None, seed: int = 0, repeats: int = 1,
             query_every: int = 1, m: float = 0.01, lock_insertion: bool = False, limit: int | None = None, progress: bool = False,
             dataset: str | None = None) -> list[dict]:
    store = Store(store_root)
    sim, ep = store_settings(store)
    init = init or ep.init  # the start the store's episodes used, unless asked otherwise
    policy = make_policy(policy_spec, run)
    views = tuple(policy.views) if hasattr(policy, "views") else ep.views
    table = store.read_table("trajectories")
    if table is None:
        raise InputError("no trajectories table (build the store first)", file=store.table_path("trajectories"))
    rows = [r for r in table.to_pylist() if r["accepted"] and (split == "all" or r.get("split") == split) and (dataset is None or r["dataset"] == dataset)]
    if not rows:
        what = f"split {split!r}" + (f" of dataset {dataset!r}" if dataset else "")
        raise InputError(f"no accepted trajectories in {what} (build the splits stage, or pick another split)", file=store.table_path("trajectories"))
    rows = rows[:limit] if limit else rows
    by_vertebra: dict = {}
    for r in table.to_pylist():
        by_vertebra.setdefault((r["subject"], r["level"]), {})[r["side"]] = r
    run_name = Path(run).name if run else policy_spec
    digest = getattr(policy, "meta", {}).get("dataset_digest", "")
    out, volumes, surfaces = [], {}, {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(rows) * repeats, desc=f"eval {policy.name}", unit="rollout")
    for r in rows:
        sides = by_vertebra[(r["subject"], r["level"])]
        vf = vertebra_frame(store, r["subject"], r["level"], sides)
        if r["import_key"] not in volumes:
            volumes.clear()
            volumes[r["import_key"]] = load_volume(store, r["subject"], r["import_key"])
        key = (r["subject"], r["level"])
        if key not in surfaces:
            g = store.open_object("import", r["import_key"])
            plan = store.open_object("plan", r["key"])
            surfaces = {key: (BoneSurface(np.asarray(g[f"meshes/{r['level']}/vertices"][...]), np.asarray(g[f"meshes/{r['level']}/faces"][...])), np.asarray(plan["pose"][...]), plan)}
        surface, vpose, plan = surfaces[key]
        tgt = Target(r["trajectory"], r["side"], np.array(r["entry_mm"]), np.array(r["target_mm"]), vf.right, vf.isocentre, vf.ap_beam)
        isthmus = None
        if r["isthmus_found"] and f"isthmus/{r['side']}" in plan:
            isthmus = (np.asarray(plan[f"isthmus/{r['side']}"][...]), np.array(r["isthmus_centre_mm"]), np.array(r["isthmus_normal"]))
        for rep in range(repeats):
            s = _seed(seed, r["trajectory"], rep)
            rng = np.random.default_rng(s)
            offsets = random_offsets(rng, sim.carm)
            start = initial_pose(rng, tgt, ep, init)
            cams = cameras(vf, sim, offsets, views)
            scene = Scene(volumes[r["import_key"]], cams, sim.spectrum(), sim.cannula, step_mm=sim.step_mm, photons=photons_per_view(cams, sim))
            policy.reset(start, tgt, ep, np.random.default_rng([s, 1]))
            t0 = time.perf_counter()
            res = rollout(scene, views, policy, start, tgt, ep.steps, query_every, m, lock_insertion, noise=np.random.default_rng([s, 2]))
            g = grade(surface, res.final_pose, r["side"], vpose, tgt.entry, tgt.target, isthmus=isthmus)
            out.append({
                "run": run_name, "checkpoint_digest": digest, "policy": policy.name, "split": r.get("split") or "", "subject": r["subject"], "dataset": r["dataset"],
                "level": r["level"], "side": r["side"], "trajectory": r["trajectory"], "repeat": rep, "init": init, "inputs": ",".join(views), "seed": s,
                "grade": g.grade, "acceptable": g.acceptable, "breach_mm": g.breach_mm, "breach_direction": g.direction, "extra_pedicular": g.extra_pedicular,
                "inserted": g.inserted, "entry_mm": g.entry_mm, "angle_deg": g.angle_deg, "depth_mm": g.depth_mm, "steps": res.steps,
                "post_insertion_updates": res.post_insertion_updates, "reached_depth": res.reached_depth, "seconds": time.perf_counter() - t0,
            })
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return out


_cat = pa.dictionary(pa.int32(), pa.string())
EVAL_SCHEMA = pa.schema(
    [
        ("run", _cat), ("checkpoint_digest", pa.string()), ("policy", _cat), ("split", _cat), ("subject", _cat), ("dataset", _cat),
        ("level", _cat), ("side", _cat), ("trajectory", pa.string()), ("repeat", pa.int32()), ("init", _cat), ("inputs", _cat),
        ("seed", pa.uint64()), ("grade", _cat), ("acceptable", pa.bool_()), ("breach_mm", pa.float64()), ("breach_direction", _cat),
        ("extra_pedicular", pa.bool_()), ("inserted", pa.bool_()), ("entry_mm", pa.float64()), ("angle_deg", pa.float64()),
        ("depth_mm", pa.float64()), ("steps", pa.int32()), ("post_insertion_updates", pa.int32()), ("reached_depth", pa.bool_()),
        ("seconds", pa.float64()),
    ]
)  # fmt: skip


def write_table(rows: list[dict], path: str, params: dict) -> None:
    """The evaluation table (``EVAL_SCHEMA``; the eval's params in the metadata)."""
    t = pa.Table.from_pylist(rows, schema=EVAL_SCHEMA)
    t = t.replace_schema_metadata({b"xspine.table": b"eval", b"xspine.params": json.dumps(params).encode()})
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(t, path)
