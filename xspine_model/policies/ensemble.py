"""ACT's temporal ensembling: every past chunk's prediction for the current step, combined.

At step t the chunks queried at steps q <= t with t - q < H each predict an
action for t. Offline: a_t = sum_i w_i a^(i) / sum_i w_i with w_i =
exp(-m i), i = 0 the oldest prediction (older predictions weigh more; m =
0.01 in ACT). Online (``TemporalEnsembler``): per future step a running sum
of weighted predictions and of weights; a new chunk's prediction for a step
that already has k predictions gets index i = k. The two agree exactly
(tested). Flags come out soft: the phase one-hot is argmaxed and the side
flag thresholded at 0.5.
"""

from __future__ import annotations

import numpy as np

from xspine_data.motion import ACTION_DIM

#: ACT's ensembling weight (Zhao et al. 2023): the default of every rollout that is told none
ACT_M = 0.01


def offline(chunks: dict[int, np.ndarray], t: int, m: float, horizon: int | None = None) -> np.ndarray:
    """The ensembled action at step t from {query step q: chunk (H, A)}, each chunk cut at ``horizon`` if given."""
    preds = [chunks[q][t - q] for q in sorted(chunks) if 0 <= t - q < min(len(chunks[q]), horizon or len(chunks[q]))]
    w = np.exp(-m * np.arange(len(preds)))
    return (w[:, None] * np.stack(preds)).sum(axis=0) / w.sum()


class TemporalEnsembler:
    def __init__(self, horizon: int, m: float = ACT_M, action_dim: int = ACTION_DIM):
        self.h, self.m = horizon, m
        self.sum = np.zeros((horizon, action_dim))
        self.weight = np.zeros(horizon)
        self.count = np.zeros(horizon, int)

    def add(self, chunk: np.ndarray) -> None:
        """A chunk queried at the current step (row 0 is for the current step)."""
        n = min(len(chunk), self.h)
        w = np.exp(-self.m * self.count[:n])
        self.sum[:n] += w[:, None] * chunk[:n]
        self.weight[:n] += w
        self.count[:n] += 1

    def pop(self) -> np.ndarray:
        """The ensembled action for the current step; then advance one step."""
        if self.weight[0] == 0:
            raise RuntimeError("Expected a chunk covering the current step (query at least every H steps).")
        a = self.sum[0] / self.weight[0]
        self.sum = np.roll(self.sum, -1, axis=0)
        self.weight = np.roll(self.weight, -1)
        self.count = np.roll(self.count, -1)
        self.sum[-1], self.weight[-1], self.count[-1] = 0.0, 0.0, 0
        return a


def harden(action: np.ndarray, side: int | None = None) -> np.ndarray:
    """Argmax the phase one-hot; the side flag thresholded (or set to the known side)."""
    out = np.array(action, float)
    phase = int(np.argmax(out[7:10]))
    out[7:10] = 0.0
    out[7 + phase] = 1.0
    out[10] = float(side) if side is not None else float(out[10] >= 0.5)
    return out
