"""Stage ``corrections`` (per accepted train trajectory x repeat): DAgger's data, as store objects.

A policy checkpoint runs closed-loop from fresh seeded starts and view
offsets (drawn as episodes draw theirs, from a generator seeded by the
unit's key); with probability ``beta`` a step executes the expert's action
instead (DAgger's mixture; 0: the policy alone). At every visited pose the
object stores the four views and the expert's corrective chunk from that
pose (``episode_scene.corrective_actions``). Training on expert episodes
plus these teaches the policy to recover from its own mistakes.

Its key holds the checkpoint's content digest (sha256 of the file), the
params and the trajectory's plan and import keys: a new checkpoint makes
new corrections, the same one reuses them, and the same store, checkpoint
and params give the same objects byte for byte (at a fixed thread count).
Only subjects of the train split get corrections, and every row records
that split; ``xspine_data.dataset.Episodes(..., corrections=[digest])``
joins them to the train split (never to val or test) for training.

The object has the episode layout (``xspine_data.stages.episodes``: images,
poses, phase, final_pose, projections, intrinsics, extrinsics, attrs) with
its poses where the policy went, and::

    actions         (T, 11) float64     the expert's first corrective action at each pose
    chunks          (T, H, 11) float64  the expert's chunk from each pose (H = params horizon)
    chunk_steps     (T,) int32          real steps of each chunk (the rest is zero)
    executed        (T, 11) float64     the action taken from each pose (zero: none, it stopped)
    expert_executed (T,) bool           whether that was the expert's (the beta mixture)

This stage is a plugin of ``xspine_data``'s pipeline (entry point group
``xspine.stages``): ``xspine_data`` imports nothing of ``xspine_model``, so
it is built by ``xspine-model corrections`` (``build``), not by
``xspine-data build``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa

from xspine_data.config import EpisodeParams, SimParams
from xspine_data.errors import ConfigError, InputError
from xspine_data.stages import episodes as episodes_stage
from xspine_data.stages.base import BuildPlan, Unit, mark_cached
from xspine_data.store import Store
from xspine_data.store.hashing import artifact_key
from xspine_data.store.tables import CAT, table_schema

from ..policies.ensemble import ACT_M

NAME = "corrections"
VERSION = "2"  # 2: ends as every rollout does, by the policy or the budget (no stop at the planned depth)

_EPISODE_COLUMNS = [
    f
    for f in episodes_stage.SCHEMAS["episodes"]
    if f.name not in ("stale", "n_navigation", "n_orientation", "n_insertion")
]
SCHEMAS = {
    "corrections": table_schema(
        "corrections",
        [
            *[(f.name, f.type, (f.metadata or {}).get(b"doc", b"").decode()) for f in _EPISODE_COLUMNS],
            ("source", CAT, '"correction"'),
            ("round", pa.int32(), "DAgger round that made it (1: corrections of the first policy)"),
            ("policy_digest", pa.string(), "sha256 of the checkpoint file that was rolled out"),
            ("beta", pa.float64(), "probability that a step executed the expert's action"),
            ("expert_fraction", pa.float64(), "share of the steps that executed the expert's action"),
            ("stopped", CAT, "why the rollout ended: policy (it said it was done) | budget"),
            ("stale", pa.bool_(), "kept from an earlier build because this one failed for its subject"),
        ],
        "one row per correction rollout (stage corrections, xspine-model corrections)",
    ),
}

_POLICY: dict = {}  # digest -> policy, one per worker process
_VOLUMES = None  # episode_scene.Volumes, made on first use


def file_digest(path: str | Path) -> str:
    """sha256 of a checkpoint file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass(frozen=True)
class CorrectionParams:
    """checkpoint : the policy's safetensors file (its digest, not its path, is in the key);
    round : the DAgger round these corrections are for; beta : probability of executing the
    expert's action; repeats : rollouts per trajectory; seed : of the starts; init : random |
    center; max_steps : the rollout budget (1.5 T of the store's episodes when 0); horizon :
    steps of each stored expert chunk (at least the policy's chunk); query_every and m : as in
    eval (``make_params`` takes the policy's own m when given none); shots : the shot budget of
    each rollout, as eval's ``--shots`` (0: unlimited; the policy sees new images only where it
    asks for a shot, and the first shot past the budget ends the rollout, ``stopped`` then
    "out_of_shots"); sim and episodes : the store's episode settings
    (``evaluation.evaluate.store_settings``)."""

    checkpoint: str
    policy_digest: str
    round: int = 1
    beta: float = 0.0
    repeats: int = 1
    seed: int = 0
    init: str = "random"
    max_steps: int = 0
    horizon: int = 20
    query_every: int = 1
    m: float = ACT_M
    shots: int = 0
    sim: dict = field(default_factory=dict)
    episodes: dict = field(default_factory=dict)

    def __post_init__(self):
        if not 0.0 <= float(self.beta) <= 1.0:
            raise ConfigError(f"Expected beta in [0, 1]. Got {self.beta!r} instead.", option="beta")
        for name, lo in (("round", 0), ("repeats", 1), ("seed", 0), ("max_steps", 0), ("horizon", 1), ("shots", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"Expected a whole number >= {lo} for {name}. Got {v!r} instead.", option=name)
        if self.init not in ("random", "center"):
            raise ConfigError(f"Expected init random or center. Got {self.init!r} instead.", option="init")

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "checkpoint"}
        d["beta"] = float(self.beta)
        if not self.shots:  # unlimited, as every correction was before budgets: their keys stand
            del d["shots"]
        return d

    @property
    def sim_params(self) -> SimParams:
        return SimParams(**self.sim)

    @property
    def episode_params(self) -> EpisodeParams:
        return EpisodeParams(**{**self.episodes, "views": tuple(self.episodes["views"])})


def make_params(store: Store, checkpoint: str | Path, **kw) -> CorrectionParams:
    """Params for ``checkpoint`` on ``store``, refusing (one line, before any work) a missing or
    unreadable checkpoint, and one whose views the store's episodes lack."""
    from ..evaluation.evaluate import store_settings
    from ..evaluation.rollout import policy_m
    from ..training.checkpoint import load

    path = Path(checkpoint)
    if path.is_dir():
        path = path / "checkpoints" / "best.safetensors"
    policy, _, _ = load(path)  # CheckpointError: the file and why
    sim, ep = store_settings(store)
    missing = [v for v in policy.views if v not in ep.views]
    if missing:
        from ..training.checkpoint import CheckpointError

        raise CheckpointError(f"{path}: the policy sees views {missing} that the store's episodes lack ({ep.views}).")
    if kw.get("m") is None:
        kw["m"] = policy_m(policy)
    p = CorrectionParams(str(path.resolve()), file_digest(path), sim=sim.to_dict(), episodes=ep.to_dict(), **kw)
    return replace(p, horizon=max(p.horizon, int(policy.horizon)))


def params(pipeline):
    """The contract's hook: a plugin stage's params come from its caller (``make_params``)."""
    raise ConfigError("The corrections stage takes its params from xspine-model corrections, not a pipeline.")


def plan_units(plan: BuildPlan, store: Store, cache) -> None:
    """``repeats`` units per accepted trajectory of the train split."""
    p: CorrectionParams = plan.params_of(NAME)
    table = store.read_table("trajectories")
    if table is None:
        raise InputError("no trajectories table (build the store first)", file=store.table_path("trajectories"))
    rows = table.to_pylist()
    by_vertebra: dict = {}
    for r in rows:
        by_vertebra.setdefault((r["subject"], r["level"]), []).append(r)
    train = [r for r in rows if r["accepted"] and r.get("split") == "train"]
    if not train:
        raise InputError(
            "no accepted trajectories in the train split (build episodes and splits first)",
            file=store.table_path("trajectories"),
        )
    for r in train:
        payload = {
            k: r[k] for k in ("subject", "dataset", "level", "side", "trajectory", "entry_mm", "target_mm", "split")
        }
        payload["sides"] = episodes_stage.pedicle_sides(by_vertebra[(r["subject"], r["level"])])
        for rep in range(p.repeats):
            u = Unit(NAME, r["subject"], r["level"], f"{r['side']}/{rep}", payload=payload)
            u.inputs = {"trajectory": r["trajectory"], "plan": r["key"], "import": r["import_key"], "repeat": rep}
            u.key = artifact_key(NAME, VERSION, p.to_dict(), u.inputs)
            mark_cached(u, store)
            plan.units.append(u)


def _policy_of(p: CorrectionParams):
    if p.policy_digest not in _POLICY:
        from ..training.checkpoint import CheckpointError, load

        if not Path(p.checkpoint).is_file() or file_digest(p.checkpoint) != p.policy_digest:
            raise CheckpointError(f"{p.checkpoint}: changed or removed since the corrections were planned")
        _POLICY.clear()
        _POLICY[p.policy_digest] = load(p.checkpoint)[0]
    return _POLICY[p.policy_digest]


def run(payload: dict, p: CorrectionParams, inputs: dict, key: str, store: Store) -> dict[str, list[dict]]:
    from xspine_data.episode_scene import Target, Volumes, draw_start, episode_scene
    from xspine_data.scenes import vertebra_frame

    policy = _policy_of(p)
    sim, ep = p.sim_params, p.episode_params
    subject, level, side = payload["subject"], payload["level"], payload["side"]
    seed = int(key[:16], 16)
    vf = vertebra_frame(store, subject, level, payload["sides"])
    tgt = Target.of(payload, vf)
    start = draw_start(np.random.default_rng(seed), tgt, sim, ep, p.init)
    global _VOLUMES
    _VOLUMES = _VOLUMES or Volumes()
    scene = episode_scene(vf, _VOLUMES.get(store, subject, inputs["import"]), sim, ep.views, start.offsets)
    steps = p.max_steps or (3 * ep.steps) // 2
    roll = corrected_rollout(scene, ep, policy, start.pose, tgt, steps, p, seed, level)
    t = len(roll["poses"])
    names = list(ep.views)
    h, w = roll["images"].shape[-2:]
    ids = {
        "episode": f"{payload['trajectory']}/correction/{p.policy_digest[:12]}/{inputs['repeat']}",
        "subject": subject,
        "level": level,
        "side": side,
        "trajectory": payload["trajectory"],
        "repeat": int(inputs["repeat"]),
        "seed": seed,
    }
    extra = {
        "source": "correction",
        "round": p.round,
        "policy_digest": p.policy_digest,
        "beta": float(p.beta),
        "stopped": roll["stopped"],
    }
    row = {
        **episodes_stage.episode_row(ids, payload, key, inputs, names, t, int(h), p.init, start),
        **extra,
        "expert_fraction": float(roll["expert_executed"].mean()) if t else 0.0,
        "stale": False,
    }
    chunk = (min(episodes_stage.CHUNK_STEPS, t), len(names), h, w)
    arrays = {
        "images": (roll["images"], chunk, {"codec": "frames"}),
        "actions": (roll["chunks"][:, 0].copy(), None),
        "chunks": (roll["chunks"], None),
        "chunk_steps": (roll["chunk_steps"], None),
        "executed": (roll["executed"], None),
        "expert_executed": (roll["expert_executed"], None),
        "poses": (roll["poses"], None),
        "phase": (np.argmax(roll["chunks"][:, 0, 7:10], axis=1).astype(np.uint8), None),
        "final_pose": (tgt.final_pose, None),
        **episodes_stage.camera_arrays(scene.cameras, names),
    }
    attrs = episodes_stage.episode_attrs(ids, tgt.entry, tgt.target, start, p.init, names, **extra)
    meta = {"version": VERSION, "params": p.to_dict(), "inputs": inputs, "rows": {"corrections": [row]}}
    store.write_object(NAME, key, arrays, attrs, meta)
    return {"corrections": [row]}


def corrected_rollout(
    scene, ep: EpisodeParams, policy, start: np.ndarray, tgt, steps: int, p, seed: int, ep_level: str | None = None
) -> dict:
    """The policy from ``start`` (the expert's action instead with probability ``p.beta``), for at
    most ``steps`` steps on the treated level ``ep_level``, recording at every visited pose all of
    ``ep.views`` (as episodes store them) and the expert's corrective chunk. The policy sees its
    own views only (``rollout``'s observation); as every rollout, it ends when the policy says it
    is done or at the budget, never at the planned depth: past the target the expert's
    correction takes the tip back to it and stops, which is how a policy learns to stop. Under a
    shot budget (``p.shots``) the policy is shown the views only where it asks for a shot
    (``wants_shot``, as ``rollout``), every pose is still recorded and labelled, and the first shot
    asked for past the budget ends the rollout (``stopped`` "out_of_shots")."""
    from xspine_data.episode_scene import corrective_actions, path_mm
    from xspine_data.motion import apply_action
    from xspine_data.sim.quantise import dequantise, quantise

    from ..policies import Observation
    from ..policies.ensemble import TemporalEnsembler, harden

    views, seen = list(ep.views), tuple(policy.views)
    sel = [views.index(v) for v in seen]
    projections = np.stack([scene.cameras[v].P for v in seen])
    side = 0 if tgt.side == "left" else 1
    told = getattr(policy, "executed", None)  # as in ``rollout``
    pace = path_mm(start, tgt, ep) / (ep.steps - 1)
    noise, mix = np.random.default_rng([seed, 1]), np.random.default_rng([seed, 3])
    policy.reset()
    ens = TemporalEnsembler(policy.horizon, p.m)
    pose = start.copy()
    rec: dict[str, list] = {k: [] for k in ("images", "poses", "chunks", "chunk_steps", "executed", "expert_executed")}
    stopped, taken = "budget", 0
    for t in range(steps):
        frames = scene.render(pose, noise)
        images = np.stack([quantise(frames[v]) for v in views])
        expert = corrective_actions(pose, tgt, ep, pace)
        label = np.zeros((p.horizon, expert.shape[1]))
        label[: min(len(expert), p.horizon)] = expert[: p.horizon]
        rec["images"].append(images)
        rec["poses"].append(pose.copy())
        rec["chunks"].append(label)
        rec["chunk_steps"].append(min(len(expert), p.horizon))
        if t % p.query_every == 0:
            shown = None
            if getattr(policy, "wants_shot", True):
                if p.shots and taken >= p.shots:
                    stopped = "out_of_shots"
                    rec["executed"].append(np.zeros(expert.shape[1]))
                    rec["expert_executed"].append(False)
                    break
                shown, taken = dequantise(images[sel]), taken + 1
            left = p.shots - taken if p.shots else None
            ens.add(policy.chunk(Observation(t, shown, projections, seen, side, ep_level, left)))
        if getattr(policy, "done", False):
            stopped = "policy"
            rec["executed"].append(np.zeros(expert.shape[1]))
            rec["expert_executed"].append(False)
            break
        a = harden(ens.pop(), side)
        use_expert = bool(mix.random() < p.beta)
        if use_expert:
            a = expert[0].copy()
        rec["executed"].append(a.copy())
        rec["expert_executed"].append(use_expert)
        if told is not None:
            told(a)
        pose = apply_action(pose, a)
    return {
        "images": np.stack(rec["images"]),
        "poses": np.stack(rec["poses"]),
        "chunks": np.stack(rec["chunks"]),
        "chunk_steps": np.asarray(rec["chunk_steps"], np.int32),
        "executed": np.stack(rec["executed"]),
        "expert_executed": np.asarray(rec["expert_executed"], bool),
        "stopped": stopped,
    }


def build(store_root: str, checkpoint: str | Path, workers: int | None = None, on_done=None, **kw):
    """Corrections of ``checkpoint`` on the store's train split (``pipeline.build_stage``); ``kw``
    are ``CorrectionParams`` fields. Returns the ``BuildResult``."""
    from xspine_data.pipeline import build_stage

    p = make_params(Store(store_root), checkpoint, **kw)
    return build_stage(store_root, NAME, p, workers=workers, on_done=on_done)
