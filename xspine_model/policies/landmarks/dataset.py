"""The landmark policy's training samples: random (episode, t) frames with each view's landmark
pixels and visibility, projected from the stored poses and plan (``Episode.landmarks``)."""

from __future__ import annotations

import numpy as np
import torch

from ...datasets.augment import move_labels
from ...datasets.windows import ChunkDataset
from .config import Stats


class LandmarkDataset(ChunkDataset):
    """Random (episode, t) frames: normalised images of the model's views, the side,
    and each view's landmark pixels (V, K, 2) with their visibility (V, K)."""

    def __init__(
        self,
        store_root,
        split,
        cfg,
        stats: Stats,
        samples: int,
        seed: int,
        ids,
        augment=None,
        corrections=None,
        phase_weights=None,
    ):
        super().__init__(
            store_root, split, cfg.model.views, 1, stats, samples, seed, ids, augment, corrections, phase_weights
        )
        self.shaft_mm = cfg.model.shaft_mm

    def item(self, eid: str, t: int) -> dict:
        ep = self.open(eid)
        uv, vis = ep.landmarks(t, self.shaft_mm)
        obs = self.observation(ep, t)
        size = tuple(obs["images"].shape[-2:])
        uv, vis = move_labels(uv[self.view_index], vis[self.view_index], obs.pop("shifts"), size)
        return {**obs, "uv": torch.from_numpy(uv.astype(np.float32)), "visible": torch.from_numpy(vis)}


def dataset(store_root, split, cfg, stats: Stats, samples, seed, ids, training: bool = False) -> LandmarkDataset:
    """Frames and their landmark labels (the kind interface: as ``policies.act.dataset``); ``training``: the
    training set, with the run config's ``[augment]`` and ``[train] corrections``."""
    return LandmarkDataset(
        store_root,
        split,
        cfg,
        stats,
        samples,
        seed,
        ids,
        cfg.augment if training else None,
        cfg.train.corrections if training else None,
        cfg.train.phase_weights if training else None,
    )
