"""The policy interface: what training, rollout, evaluation and checkpoints know of a policy.

A policy kind is one module (or package: ``policies/landmarks/``) plus one line in ``KINDS``. It defines

- ``Config``: a frozen dataclass, the ``[model]`` table of a run config
  (its ``kind`` field names the kind);
- ``Policy``: a ``torch.nn.Module`` built as ``Policy(cfg, stats)`` with
  ``loss(batch, train) -> (loss, parts)`` (``train``: the ``[train]``
  table; ``parts`` has at least ``loss``), ``parameter_groups(train) -> [...]``
  (AdamW groups), ``reset()`` (a new rollout), ``chunk(obs) -> (horizon, 11)``
  actions in physical units, and the attributes ``views`` and ``horizon``;
  optionally ``executed(action)``, which every rollout calls with each action (11,) it
  executes (a robot knows what it commanded: ACT's motion check);
- ``Stats``: its statistics (``to_dict`` / ``from_dict``), computed from the
  train episodes by ``train_stats(episodes, run_cfg)``; they travel with
  the checkpoint;
- ``dataset(store_root, split, run_cfg, stats, samples, seed, ids)``: its
  training windows (``datasets.windows.ChunkDataset`` or a subclass), dicts of tensors
  that ``Policy.loss`` takes batched.

A policy sees what a calibrated bi-plane C-arm gives and nothing else:
``Observation`` holds the images, each view's projection matrix, the
target side and the treated level. The plan and the cannula's true pose never reach it (the
reference policies in ``evaluation.rollout`` are scripted from the plan, and say so).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from xspine_data.errors import ConfigError

KINDS: dict[str, str] = {
    "act": "xspine_model.policies.act",
    "landmarks": "xspine_model.policies.landmarks",
}


@dataclass(frozen=True)
class Observation:
    """What the C-arm gives at step ``t``.

    images : (V, H, W) float32 -ln(I/I0), as stored (``xspine_data.scenes.observe``), or None
        where the policy asked for no new shot (its ``wants_shot``, ``evaluation.rollout``);
    projections : (V, 3, 4) float64 world mm -> homogeneous pixels, per view;
    views : the view names in that order; side : 0 left, 1 right; level : the treated
    vertebra ("T12"; a procedure knows it as it knows the side), None where unknown (only a
    policy that does not read it, or that refuses, then runs); shots_left : the shots the
    rollout's budget still allows after this one (None: no budget), which a policy may plan with."""

    t: int
    images: np.ndarray
    projections: np.ndarray
    views: tuple[str, ...]
    side: int
    level: str | None = None
    shots_left: int | None = None


def kind_module(kind: str) -> ModuleType:
    """The module of a registered policy kind (imported on first use)."""
    if kind not in KINDS:
        raise ConfigError(f"Expected a policy kind in {sorted(KINDS)}. Got {kind!r} instead.")
    return importlib.import_module(KINDS[kind])


def build(model_cfg, stats):
    """A fresh policy of ``model_cfg.kind`` with its statistics."""
    return kind_module(model_cfg.kind).Policy(model_cfg, stats)


def parameter_count(model) -> int:
    """Trainable and frozen parameters of a policy (any ``torch.nn.Module``)."""
    return sum(p.numel() for p in model.parameters())
