"""ACT's training windows: ``datasets.windows.ChunkDataset``'s (images, action chunk, mask, side),
and with ``[model] camera_tokens`` each view's calibration (``tokens.camera_features``) of its
projection matrix, with ``geometry_tokens`` the matrices themselves ("projections", for the
triangulation), both moved with the view when the augmentation shifts it."""

from __future__ import annotations

import torch

from ...datasets.windows import ChunkDataset
from .tokens import camera_features, shifted


class ActDataset(ChunkDataset):
    def __init__(self, *args, cameras: bool = False, projections: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.cameras, self.projections = cameras, projections

    def extras(self, ep, shifts, size) -> dict:
        if not (self.cameras or self.projections):
            return {}
        P = shifted(ep.projections[self.view_index], shifts)
        out = {}
        if self.cameras:
            out["cameras"] = torch.from_numpy(camera_features(P, size))
        if self.projections:
            out["projections"] = torch.from_numpy(P)
        return out
