"""ACT's training windows: ``datasets.windows.ChunkDataset``'s (images, action chunk, mask, side);
the recipe's carry, instead of their images, the frozen detector's cached outputs at their step
("features", "uv", "vis", "spread", "image_size": ``policies.act.cache``) and each view's
calibration (``tokens.camera_features``) of its projection matrix, and with its geometry the
matrices themselves ("projections", for the triangulation) and the entry and target averaged
over the episode's steps so far ("memory")."""

from __future__ import annotations

import numpy as np
import torch

from xspine_data.errors import InputError

from ...datasets.windows import ChunkDataset, held
from .tokens import camera_features, shifted


class ActDataset(ChunkDataset):
    def __init__(self, *args, cameras: bool = False, projections: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.cameras, self.projections = cameras, projections
        self.reader = None  # a ``cache.Reader`` (``policies.act.prepare``): windows of cached detector outputs

    def item(self, eid: str, t: int) -> dict:
        if self.reader is None:
            if self.cameras:  # the recipe's
                raise InputError(
                    f"episode {eid}: ACT's recipe reads its windows from the backbone's cache, "
                    "which was not built (policies.act.prepare)"
                )
            return super().item(eid, t)
        ep = self.open(eid)
        acts, mask = held(*ep.window(t, self.chunk))
        cached = self.reader.get(eid, ep.projections[self.view_index], ep.executed)
        out = {
            "side": torch.tensor(int(ep.actions[0, 10]), dtype=torch.long),
            "actions": torch.from_numpy(self.stats.normalise_actions(acts)),
            "mask": torch.from_numpy(mask),
            "image_size": torch.from_numpy(cached["size"]),
            **{k: torch.from_numpy(np.ascontiguousarray(cached[k][t])) for k in ("features", "uv", "vis", "spread")},
            **self.extras(ep, np.zeros((len(self.views), 2)), tuple(int(n) for n in cached["size"])),
        }
        if "memory" in cached:
            out["memory"] = torch.from_numpy(np.ascontiguousarray(cached["memory"][t]))
        return out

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
