"""ACT's memory of the anatomy (the recipe's, with its geometry): the entry and the target averaged
over every frame of the episode seen so far.

The entry and the target are points of the patient: they stay put while the cannula moves, so
each new frame's triangulation of them is one more measurement of the same point. One frame's
detection leaves millimetres of error (on the v7 val split, ACT read from single frames ends
4.8 mm from the entry, where the landmark policy, which averages its sightings, ends 1.7 mm
from it); an average over the frames so far does not. A C-arm robot has every image it took, so
this is what the hardware gives, not the plan.

Each frame's triangulation counts by ``geometry.weights`` (its strength over one plus its
residual squared); until some frame has fixed a landmark in 3-D the average is that frame's own
triangulation. Training computes it for every step of an episode at once (``running``) from the
cached detector outputs (``policies.act.cache``); a rollout folds in one frame per query
(``Memory``); both give the same numbers (tests/test_act_memory.py).
"""

from __future__ import annotations

import torch

from ..landmarks.config import ENTRY, TARGET
from .geometry import landmarks, weights

_EMPTY = 1e-9  # total weight below which no frame has fixed the landmark yet


def frame_estimates(uv: torch.Tensor, vis: torch.Tensor, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """uv (T, V, K, 2), vis (T, V, K), P (T, V, 3, 4) -> (points (T, 2, 3) of the entry and the
    target in the scan's frame, mm, float64; their weights (T, 2))."""
    _, pts, residual, strength = landmarks(uv, vis, P)
    idx = [ENTRY, TARGET]
    return pts[:, idx], weights(residual[:, idx], strength[:, idx])


def running(points: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """points (T, 2, 3), w (T, 2) of consecutive frames -> (T, 2, 3): at each step the weighted mean
    of the frames up to and including it (that frame's own point while no weight has come in)."""
    total = torch.cumsum(w, dim=0)
    mean = torch.cumsum(w[..., None] * points, dim=0) / total.clamp_min(_EMPTY)[..., None]
    return torch.where((total > _EMPTY)[..., None], mean, points)


class Memory:
    """One rollout's running averages, a frame at a time (``running``'s sums, kept)."""

    def __init__(self):
        self.total = self.sums = None

    def add(self, points: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """points (2, 3), w (2,) of this frame -> the running means (2, 3)."""
        points, w = points.to(torch.float64), w.to(torch.float64)
        if self.total is None:
            self.total, self.sums = torch.zeros_like(w), torch.zeros_like(points)
        self.total = self.total + w
        self.sums = self.sums + w[:, None] * points
        mean = self.sums / self.total.clamp_min(_EMPTY)[:, None]
        return torch.where((self.total > _EMPTY)[:, None], mean, points)
