"""``xspine-model eval``: roll a policy out on a split's planned trajectories and grade it.

One rollout per accepted trajectory (x ``repeats``) of the split's subjects,
or, with ``replay``, one per stored episode from its own start and view
offsets (what the policy was trained on, for memorisation checks).
The imaging and motion settings are those the store's episodes were built
with (their ``[sim]`` and ``[episodes]`` params), so a policy is evaluated
in the world it was trained in. Each rollout's generator is seeded from
(seed, trajectory, repeat): its view offsets and start do not depend on the
policy, so policies are compared on identical cases.

The table (docs/tables.md, "Evaluation table"), one row per rollout: run,
checkpoint digest, policy, split, subject, dataset, level, side,
trajectory, repeat, init, inputs (views), seed, grade, acceptable,
breach_mm, breach direction, extra_pedicular, inserted, entry_mm,
angle_deg, depth_mm, steps (used) and max_steps (the budget), the
furthest phase reached, post-insertion updates, reached_depth, and what
the imaging cost: shots (bi-plane acquisitions the policy received), images
(views rendered for it) and the dose (``xspine_data.sim.dose``: dose-area
product and reference air kerma, both planes summed).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from xspine_data.config import EpisodeParams, SimParams, load_pipeline
from xspine_data.episode_scene import Target, Volumes, draw_start, episode_scene
from xspine_data.errors import ConfigError, InputError, closest
from xspine_data.geometry.corridor import BoneSurface
from xspine_data.scenes import vertebra_frame
from xspine_data.sim.dose import DETECTOR_UGY, beam_exposures
from xspine_data.store import Store
from xspine_data.store.tables import CAT, LEVEL, Categories, table_schema, to_table

from ..policies import KINDS
from .grading import GRADES, grade
from .rollout import ExpertPolicy, NoisyExpert, policy_m, rollout

SHOT_MODES = ("every", "checks")


def make_policy(spec: str | None, run: str | None, shot_mode: str = "every"):
    """A reference policy (expert, noisy-expert:K) or the trained policy of ``run``
    (a run folder: its best checkpoint, or a checkpoint file); a kind named in
    ``spec`` must be the checkpoint's. ``shot_mode`` ``checks``: the policy asks for a shot only
    where it needs one (the landmark policy's and ACT's ``check_shots``; the reference policies' ``phases``
    schedule); ``every``: a shot at every query."""
    if shot_mode not in SHOT_MODES:
        raise ConfigError(f"Expected a shot mode in {SHOT_MODES}. Got {shot_mode!r} instead.", option="shot-mode")
    schedule = "phases" if shot_mode == "checks" else "every"
    if spec == "expert":
        return ExpertPolicy(schedule=schedule)
    if spec and spec.startswith("noisy-expert:"):
        try:
            k = float(spec.split(":", 1)[1])
        except ValueError:
            raise ConfigError(f"Expected noisy-expert:K with K in mm. Got {spec!r} instead.", option="policy") from None
        return NoisyExpert(k, schedule=schedule)
    if spec is not None and spec not in KINDS:
        known = [*KINDS, "expert", "noisy-expert:K"]
        raise ConfigError(
            f"Expected a policy kind ({', '.join(KINDS)}), expert or noisy-expert:K. Got {spec!r} instead."
            + closest(spec, known),
            option="policy",
        )
    if not run:
        raise ConfigError(f"Policy {spec or 'trained'} needs a run folder or checkpoint.", option="run")
    from ..training.checkpoint import CheckpointError, load

    p = Path(run)
    if not p.exists():
        raise ConfigError(f"Expected a run folder or checkpoint. Got {p}, which does not exist.", option="run")
    path = p / "checkpoints" / "best.safetensors" if p.is_dir() else p
    policy, _, meta = load(path)
    if spec is not None and policy.cfg.kind != spec:
        raise CheckpointError(f"{path}: a {policy.cfg.kind} checkpoint; asked for policy {spec!r}")
    policy.name, policy.meta = policy.cfg.kind, meta
    if shot_mode == "checks":
        if "check_shots" not in {f.name for f in dataclasses.fields(policy.cfg)}:
            raise ConfigError(
                f"--shot-mode checks: a {policy.cfg.kind} policy asks for a shot at every query (it has no checks).",
                option="shot-mode",
            )
        policy.cfg = dataclasses.replace(policy.cfg, check_shots=True)
        policy.name = f"{policy.name}@checks"
    return policy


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


@dataclass
class Case:
    """One rollout to run: a trajectory row, its repeat, views and start (world RAS+ mm)."""

    row: dict
    repeat: int
    seed: int
    offsets: dict
    start: np.ndarray
    noise_seed: object


def cases(
    store: Store, rows: list[dict], repeats: int, seed: int, init: str, sim: SimParams, ep: EpisodeParams, targets
) -> list[Case]:
    """Fresh cases: view offsets and start seeded by (seed, trajectory, repeat), the same for every policy."""
    out = []
    for r in rows:
        for rep in range(repeats):
            s = _seed(seed, r["trajectory"], rep)
            start = draw_start(np.random.default_rng(s), targets(r), sim, ep, init)
            out.append(Case(r, rep, s, start.offsets, start.pose, [s, 2]))
    return out


def replay_cases(store: Store, rows: list[dict], split: str) -> list[Case]:
    """One case per stored episode of the trajectories: its own start, view offsets and noise."""
    from xspine_data.dataset import Episodes

    eps = Episodes(store)
    by_traj: dict = {}
    for e in eps.rows.values():
        by_traj.setdefault(e["trajectory"], []).append(e)
    out = []
    for r in rows:
        for e in sorted(by_traj.get(r["trajectory"], []), key=lambda e: e["repeat"]):
            ep = eps.open(e["episode"])
            seed = int(e["key"][:16], 16)  # the episode's own generator (stages.episodes)
            out.append(Case(r, int(e["repeat"]), seed, dict(ep.attrs["offsets"]), ep.poses[0].copy(), [seed, 1]))
    if not out:
        raise InputError(
            f"no episodes of the accepted trajectories in split {split!r} to replay", file=store.table_path("episodes")
        )
    return out


def evaluate(
    store_root: str,
    policy_spec: str | None,
    split: str = "test",
    init: str | None = None,
    run: str | None = None,
    seed: int = 0,
    repeats: int = 1,
    query_every: int = 1,
    m: float | None = None,
    lock_insertion: bool = False,
    limit: int | None = None,
    progress: bool = False,
    dataset: str | None = None,
    max_steps: int | None = None,
    replay: bool = False,
    out: str | None = None,
    resume: bool = False,
    params: dict | None = None,
    policy=None,
    on_rollout=None,
    stop: tuple[float, float, int] | None = None,
    detector_ugy: float = DETECTOR_UGY,
    shots: int | None = None,
    shot_mode: str = "every",
) -> list[dict]:
    """Roll out and grade; returns the rows. With ``out`` the table is rewritten after every
    rollout (an interrupted eval keeps what it finished) and ``resume`` skips the cases the
    table already holds, if it was written with the same ``params``. ``m`` None: the policy's own
    ensembling weight (``rollout.policy_m``), which the table's params then record. ``policy``: a
    policy object instead of ``policy_spec`` and ``run`` (a benchmark's variant of a trained one).
    ``on_rollout(row, result, grade_at, plan)``: called after every rollout with its table row, its
    ``RolloutResult``, ``grade_at(pose) -> dict``, which grades any (4, 4) pose of it as the row
    was graded, and the plan (``episode_scene.Target``), for a benchmark to compare with
    (``benchmarks/bench_stop.py`` grades each stop rule's pose from one long rollout). ``stop``:
    (stop_mm, stop_deg, stop_steps) in place of the ACT run's own stop (a rollout setting).
    ``detector_ugy``: the automatic exposure control's detector air kerma per frame, for the dose
    of noise-free stores (``xspine_data.sim.dose``). ``shots``: the shot budget of every rollout
    (None: unlimited); ``shot_mode``: see ``make_policy``."""
    if init is not None and init not in ("random", "center"):
        raise ConfigError(f"Expected init random or center. Got {init!r} instead.", option="init")
    if init is not None and replay:
        raise ConfigError("A replay starts from the stored episodes: give no init.", option="init")
    if shots is not None and (isinstance(shots, bool) or not isinstance(shots, int) or shots < 1):
        raise ConfigError(f"Expected a shot budget of at least 1. Got {shots!r} instead.", option="shots")
    # a bad run fails before the store is read
    policy = make_policy(policy_spec, run, shot_mode) if policy is None else policy
    if stop is not None:
        if "stop_steps" not in getattr(getattr(policy, "cfg", None), "ROLLOUT_ONLY", ()):
            raise ConfigError(f"--stop is ACT's own stop; policy {policy.name} has none.", option="stop")
        mm, deg, k = stop
        policy.cfg = dataclasses.replace(policy.cfg, stop_mm=mm, stop_deg=deg, stop_steps=k)
    store = Store(store_root)
    sim, ep = store_settings(store)
    init = "replay" if replay else (init or ep.init)  # the start the store's episodes used, unless asked otherwise
    steps = max_steps if max_steps is not None else (3 * ep.steps) // 2
    views = tuple(policy.views) if hasattr(policy, "views") else ep.views
    table = store.read_table("trajectories")
    if table is None:
        raise InputError("no trajectories table (build the store first)", file=store.table_path("trajectories"))
    rows = [
        r
        for r in table.to_pylist()
        if r["accepted"]
        and (split == "all" or r.get("split") == split)
        and (dataset is None or r["dataset"] == dataset)
    ]
    if not rows:
        raise InputError(
            _no_trajectories(table.to_pylist(), split, dataset), file=store.table_path("trajectories"), option="split"
        )
    rows = rows[:limit] if limit else rows
    by_vertebra: dict = {}
    for r in table.to_pylist():
        by_vertebra.setdefault((r["subject"], r["level"]), {})[r["side"]] = r
    frames: dict = {}

    def frame_of(r):
        key = (r["subject"], r["level"])
        if key not in frames:
            frames[key] = vertebra_frame(store, r["subject"], r["level"], by_vertebra[key])
        return frames[key]

    def target_of(r):
        return Target.of(r, frame_of(r))

    todo = replay_cases(store, rows, split) if replay else cases(store, rows, repeats, seed, init, sim, ep, target_of)
    m = policy_m(policy) if m is None else m
    params = params or {}
    if "ensemble_m" in params and params["ensemble_m"] is None:
        params = {**params, "ensemble_m": m}
    done_rows = _resumed(out, params) if (resume and out) else []
    finished = {(r["trajectory"], int(r["repeat"])) for r in done_rows}
    todo = [c for c in todo if (c.row["trajectory"], c.repeat) not in finished]
    run_name = Path(run).name if run else policy.name
    digest = getattr(policy, "meta", {}).get("dataset_digest", "")
    result, volumes, surfaces = list(done_rows), Volumes(), {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"eval {policy.name}", unit="rollout")
    for case in todo:
        r = case.row
        vf = frame_of(r)
        key = (r["subject"], r["level"])
        if key not in surfaces:
            surfaces = {key: vertebra_grading(store, r)}
        surface, vpose, plan = surfaces[key]
        tgt = target_of(r)
        isthmus = isthmus_of(r, plan)
        scene = episode_scene(vf, volumes.get(store, r["subject"], r["import_key"]), sim, views, case.offsets)
        if hasattr(policy, "script"):  # a reference policy: scripted from the plan
            policy.script(case.start, tgt, ep, np.random.default_rng([case.seed, 1]))
        t0 = time.perf_counter()
        res = rollout(
            scene,
            views,
            policy,
            case.start,
            tgt,
            steps,
            query_every,
            m,
            lock_insertion,
            noise=np.random.default_rng(case.noise_seed),
            level=r["level"],
            shots=shots,
        )

        shot = beam_exposures(scene, views, sim, detector_ugy).values()

        def grade_at(pose, r=r, surface=surface, vpose=vpose, tgt=tgt, isthmus=isthmus):
            return grade(surface, pose, r["side"], vpose, tgt.entry, tgt.target, isthmus=isthmus).to_row()

        result.append(
            {
                "run": run_name,
                "checkpoint_digest": digest,
                "policy": policy.name,
                "split": r.get("split") or "",
                "subject": r["subject"],
                "dataset": r["dataset"],
                "level": r["level"],
                "side": r["side"],
                "trajectory": r["trajectory"],
                "repeat": case.repeat,
                "init": init,
                "inputs": ",".join(views),
                "seed": case.seed,
                **grade_at(res.final_pose),
                "steps": res.steps,
                "max_steps": steps,
                "phase_reached": res.phase,
                "post_insertion_updates": res.post_insertion_updates,
                "reached_depth": res.reached_depth,
                "shots": res.shots,
                "max_shots": shots or 0,
                "out_of_shots": res.out_of_shots,
                "images": res.shots * len(views),
                "dap_gycm2": res.shots * sum(e.dap_gycm2 for e in shot),
                "kar_mgy": res.shots * sum(e.kar_mgy for e in shot),
                "seconds": time.perf_counter() - t0,
            }
        )
        if on_rollout is not None:
            on_rollout(result[-1], res, grade_at, tgt)
        if out:
            write_table(result, out, params, store)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return result


def vertebra_grading(store: Store, r: dict):
    """What grading a trajectory row's rollouts needs from its vertebra: the bone surface (the
    import's mesh), the fitted SSM pose and the plan object (for the isthmus)."""
    g = store.open_object("import", r["import_key"])
    plan = store.open_object("plan", r["key"])
    surface = BoneSurface(
        np.asarray(g[f"meshes/{r['level']}/vertices"][...]), np.asarray(g[f"meshes/{r['level']}/faces"][...])
    )
    return surface, np.asarray(plan["pose"][...]), plan


def isthmus_of(r: dict, plan) -> tuple | None:
    """The side's isthmus (polygon, centre, normal) for grading, or None when it was not measured."""
    if r["isthmus_found"] and f"isthmus/{r['side']}" in plan:
        return (
            np.asarray(plan[f"isthmus/{r['side']}"][...]),
            np.array(r["isthmus_centre_mm"]),
            np.array(r["isthmus_normal"]),
        )
    return None


def _resumed(path: str, params: dict) -> list[dict]:
    """The rows of an earlier, interrupted eval into ``path`` (none if there is no table)."""
    if not Path(path).exists():
        return []
    t = pq.read_table(path)
    lacking = [f.name for f in EVAL_SCHEMA if f.name not in t.schema.names]
    if lacking:
        raise InputError(
            f"cannot resume: the table was written by an earlier xspine and lacks {', '.join(lacking)}; "
            "write to a new file",
            file=path,
        )
    meta = t.schema.metadata or {}
    earlier = json.loads(meta.get(b"xspine.params", b"{}"))
    if earlier != json.loads(json.dumps(params)):
        changed = sorted(k for k in set(earlier) | set(params) if earlier.get(k) != params.get(k))
        raise InputError(
            f"cannot resume: the table was written with other settings ({', '.join(changed)}); write to a new file",
            file=path,
        )
    return t.to_pylist()


_cat = CAT
EVAL_SCHEMA = table_schema(
    "eval",
    [
        ("run", _cat, "run folder name (or the reference policy's name)"),
        ("checkpoint_digest", pa.string(), 'digest of the training data of the checkpoint ("" for reference policies)'),
        ("policy", _cat, "act | landmarks | expert | noisy-expert:K"),
        ("split", _cat, "split the trajectory belongs to"),
        ("subject", _cat, "subject id (the manifest's)"),
        ("dataset", _cat, "dataset name (the manifest's)"),
        ("level", LEVEL, "vertebral level, a categorical in anatomical order (C1-C7, T1-T12, T13, L1-L5, L6, S1)"),
        ("side", _cat, "left | right (patient)"),
        ("trajectory", pa.string(), "trajectory id: subject/level/side"),
        ("repeat", pa.int32(), "case index of the trajectory (or the stored episode's repeat, with replay)"),
        ("init", _cat, "start: random | center | replay"),
        ("inputs", _cat, "views the policy saw, comma-separated"),
        ("seed", pa.uint64(), "seed of the case's generator (view offsets, start)"),
        ("grade", Categories(GRADES), "Gertzbein-Robbins grade A-E, a categorical with all five"),
        ("acceptable", pa.bool_(), "grade A or B"),
        ("breach_mm", pa.float64(), "how far the cannula leaves the bone (Gertzbein-Robbins distance), mm"),
        (
            "breach_direction",
            _cat,
            'of the worst breach: medial | lateral | anterior | posterior | superior | inferior ("" without one)',
        ),
        ("extra_pedicular", pa.bool_(), "the cannula left the pedicle (passed outside it)"),
        ("inserted", pa.bool_(), "the cannula entered the bone"),
        ("entry_mm", pa.float64(), "entry on the bone surface vs the planned entry, mm (nan if never entered)"),
        ("angle_deg", pa.float64(), "angle between the final shaft and the planned axis, degrees"),
        ("depth_mm", pa.float64(), "tip depth past the entry, mm"),
        ("target_mm", pa.float64(), "tip to the planned target, mm"),
        (
            "depth_error_mm",
            pa.float64(),
            "tip depth along the planned axis minus the planned depth, mm (< 0: short of the target)",
        ),
        ("complete", pa.bool_(), "acceptable, the tip within 5 mm of the planned target depth (grading.COMPLETE_MM)"),
        ("steps", pa.int32(), "steps the rollout used"),
        ("max_steps", pa.int32(), "its step budget"),
        ("phase_reached", _cat, "furthest phase the executed actions reached: navigation | orientation | insertion"),
        ("post_insertion_updates", pa.int32(), "translation or rotation updates after insertion began"),
        ("reached_depth", pa.bool_(), "the insertion reached the planned depth"),
        ("shots", pa.int32(), "bi-plane acquisitions the policy received"),
        ("max_shots", pa.int32(), "its shot budget (0: unlimited)"),
        ("out_of_shots", pa.bool_(), "it asked for a shot past the budget, which ended it where it stood"),
        ("images", pa.int32(), "views rendered for the policy (a crop is a window of its shot, no new exposure)"),
        (
            "dap_gycm2",
            pa.float64(),
            "dose-area product of the rollout's shots, both planes, Gy cm^2 (docs/simulator.md)",
        ),
        ("kar_mgy", pa.float64(), "reference air kerma (IEC 60601-2-43) of the rollout's shots, both planes, mGy"),
        ("seconds", pa.float64(), "wall time of the rollout and its grading, seconds"),
    ],
    "one row per graded rollout (xspine-model eval)",
)


def write_table(rows: list[dict], path: str, params: dict, store: Store | None = None) -> None:
    """The evaluation table (``EVAL_SCHEMA``), replaced atomically. Its metadata holds the eval's
    params and, with ``store``, the store's root and the generation of the manifests it read."""
    t = to_table(EVAL_SCHEMA, rows)
    meta = {**t.schema.metadata, b"xspine.params": json.dumps(params).encode()}
    if store is not None:
        trajectories = store.read_table("trajectories")
        generation = (trajectories.schema.metadata or {}).get(b"xspine.generation", b"") if trajectories else b""
        meta.update({b"xspine.store": store.root.encode(), b"xspine.generation": generation})
    t = t.replace_schema_metadata(meta)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    pq.write_table(t, tmp)
    os.replace(tmp, p)


def _no_trajectories(rows: list[dict], split: str, dataset: str | None) -> str:
    """Why a selection holds no accepted trajectory: what the table does hold."""
    what = f"split {split!r}" + (f" of dataset {dataset!r}" if dataset else "")
    accepted = [r for r in rows if r["accepted"] and (dataset is None or r["dataset"] == dataset)]
    if not accepted:
        return f"no accepted trajectories in {what}: the store has {len(rows)} trajectories, none accepted there"
    if all(not r.get("split") for r in accepted):
        return (
            f"no accepted trajectories in {what}: the store has no splits (its build stopped before the splits stage)"
        )
    counts = {}
    for r in accepted:
        counts[r["split"]] = counts.get(r["split"], 0) + 1
    held = ", ".join(f"{s} {n}" for s, n in sorted(counts.items()))
    return f"no accepted trajectories in {what}; accepted trajectories per split: {held}"
