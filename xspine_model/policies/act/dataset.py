"""ACT's training windows: ``datasets.windows.ChunkDataset``'s (images, action chunk, mask, side),
and with ``[model] camera_tokens`` each view's calibration (``tokens.camera_features``) of its
projection matrix, moved with the view when the augmentation shifts it."""

from __future__ import annotations

import torch

from ...datasets.windows import ChunkDataset
from .tokens import camera_features, shifted


class ActDataset(ChunkDataset):
    def __init__(self, *args, cameras: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.cameras = cameras

    def item(self, eid: str, t: int) -> dict:
        ep = self.open(eid)
        acts, mask = ep.window(t, self.chunk)
        obs = self.observation(ep, t)
        shifts = obs.pop("shifts")
        out = {
            **obs,
            "actions": torch.from_numpy(self.stats.normalise_actions(acts)),
            "mask": torch.from_numpy(mask),
        }
        if self.cameras:
            P = shifted(ep.projections[self.view_index], shifts)
            out["cameras"] = torch.from_numpy(camera_features(P, tuple(obs["images"].shape[-2:])))
        return out
