"""Checkpoints of any policy kind: safetensors weights with their config, statistics and dataset digest.

Nothing is ever unpickled: weights are safetensors, whose metadata (strings)
carries the policy kind, its model config, its statistics, the digest of
the train split and a format tag; optimizer state for resuming is a torch
file read with ``weights_only=True``. A checkpoint is refused, with the
reason, when it is not a safetensors file, lacks xspine metadata, names an
unknown kind, or does not match what the caller asks for (action size,
views). Checkpoints written before policy kinds existed (format
``xspine-act-1``) load as ACT.
"""

from __future__ import annotations

import json
from pathlib import Path

from xspine_data.errors import ConfigError

from ..policies import kind_module
from ..policies.landmarks.detector import with_level_film
from ..policies.weights import read

FORMAT = "xspine-policy-1"
LEGACY = {"xspine-act-1": "act"}  # format -> kind, for checkpoints that do not name theirs


class CheckpointError(ConfigError):
    """A checkpoint that cannot be used, and why."""


def save(path: str | Path, model, stats, digest: str, extra: dict | None = None) -> None:
    """Write ``model`` (any registered kind) with its ``stats`` (the kind's ``Stats``)."""
    from safetensors.torch import save_file

    meta = {
        "format": FORMAT,
        "kind": model.cfg.kind,
        "model": json.dumps({**model.cfg.__dict__, "views": list(model.cfg.views)}),
        "stats": json.dumps(stats.to_dict()),
        "dataset_digest": digest,
        **{k: json.dumps(v) for k, v in (extra or {}).items()},
    }
    tmp = Path(str(path) + ".tmp")
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(tmp), metadata=meta)
    tmp.replace(path)


def _rewrite(path: str | Path, change) -> None:
    """Rewrite a checkpoint's metadata by ``change(meta)`` (in place): the same tensors, written
    under a temporary name and renamed into place."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata() or {})
    change(meta)
    tmp = Path(str(path) + ".tmp")
    save_file(load_file(str(path)), str(tmp), metadata=meta)
    tmp.replace(path)


def replace_stats(path: str | Path, stats) -> None:
    """Rewrite a checkpoint with new ``stats`` (the kind's ``Stats``)."""
    _rewrite(path, lambda meta: meta.update(stats=json.dumps(stats.to_dict())))


def replace_rollout_settings(path: str | Path, model_cfg) -> None:
    """Rewrite a checkpoint's rollout-only model settings (the kind's ``ROLLOUT_ONLY``, e.g. ACT's
    ``ensemble_m`` and ``probe_mm``) with ``model_cfg``'s, the network's untouched: what a DAgger
    run that starts from a trained checkpoint rolls it out with."""
    skip = getattr(model_cfg, "ROLLOUT_ONLY", ())

    def change(meta: dict) -> None:
        d = json.loads(meta["model"])
        if d.get("kind", model_cfg.kind) != model_cfg.kind:
            raise CheckpointError(f"{path}: a {d.get('kind')!r} checkpoint; the config's model is {model_cfg.kind!r}.")
        meta["model"] = json.dumps({**d, **{k: getattr(model_cfg, k) for k in skip}})

    _rewrite(path, change)


def load(path: str | Path, views: tuple[str, ...] | None = None, action_dim: int | None = None):
    """(policy in eval mode, its stats, metadata) from a checkpoint, refusing mismatches."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"Expected a checkpoint file. Got {p}, which does not exist.")
    try:
        meta, tensors = read(p)
    except ConfigError as e:
        raise CheckpointError(str(e)) from None
    fmt = meta.get("format")
    if fmt != FORMAT and fmt not in LEGACY:
        raise CheckpointError(f"{p}: not an xspine policy checkpoint (format {fmt!r}, expected {FORMAT!r}).")
    kind = meta.get("kind", LEGACY.get(fmt))
    try:
        module = kind_module(kind)
    except ConfigError as e:
        raise CheckpointError(f"{p}: {e}") from None
    try:
        d = json.loads(meta["model"])
        d = module.Config.migrate({**d, "kind": kind, "views": tuple(d["views"])}, str(p))
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{p}: damaged metadata ({e}).") from None
    except ConfigError as e:  # a variant removed since it was trained
        raise CheckpointError(str(e)) from None
    try:
        cfg = module.Config(**d)
        stats = module.Stats.from_dict(json.loads(meta["stats"]))
    except (KeyError, TypeError, ValueError, ConfigError) as e:
        raise CheckpointError(f"{p}: damaged metadata ({e}).") from None
    if views is not None and tuple(views) != cfg.views:
        raise CheckpointError(f"{p}: trained on views {list(cfg.views)}; asked for {list(views)}.")
    if action_dim is not None and action_dim != cfg.action_dim:
        raise CheckpointError(f"{p}: predicts {cfg.action_dim}-D actions; asked for {action_dim}-D.")
    model = module.Policy(cfg, stats)
    try:
        model.load_state_dict(with_level_film(tensors), strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{p}: weights do not fit the recorded model ({str(e).splitlines()[0]}).") from None
    model.eval()
    return model, stats, meta
