"""Training data from episode stores: random (episode, t) windows, normalised.

A sample is the images of the model's views at step t, the action chunk
a[t : t + H] and its mask, and the target side. Past the episode's end (a
correction's: past its label's end) the chunk holds the stop, the
episode's last action, as real steps (``held``): a stopped cannula stays
stopped, which is what a policy that ends its own rollout has to learn.
ACT (Zhao et al.) pads with zeros and masks them out of the loss, so its
chunks say nothing of what follows the end and a rollout that reaches the
target goes on inserting; diffusion_policy's sequence sampler repeats the
edge action past the end, as here. Statistics come from the train split only and travel with
the checkpoint:

- actions: mean and std per dimension over every step of every train
  episode; a constant dimension (the side flag of a one-sided split) keeps
  std 1, the others are floored at ``std_floor`` (1e-4: rotation increments
  have std ~1e-3 rad, which ACT's 1e-2 floor would shrink 3-7x in the loss);
- images: one mean and std of -ln(I/I0) over a sample of train frames.

Workers open episodes lazily (zarr handles are not shared across
processes) and read one 16-step chunk per sample, never a whole episode.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass

import numpy as np
import torch

from xspine_data.anatomy.levels import procedure_index
from xspine_data.dataset import Episodes
from xspine_data.errors import InputError
from xspine_data.store import Store

from .augment import AugmentConfig, augment_views, scanner_axes


@dataclass(frozen=True)
class Stats:
    """action_mean, action_std : per action dimension; image_mean, image_std : of -ln(I/I0);
    backbone : what ACT's pretrained backbone was (``policies.act.backbone.describe``: the landmark
    run's model config and statistics, its checkpoint and that file's sha256), None without one."""

    action_mean: tuple
    action_std: tuple
    image_mean: float
    image_std: float
    backbone: dict | None = None

    def to_dict(self) -> dict:
        d = {
            "action_mean": list(self.action_mean),
            "action_std": list(self.action_std),
            "image_mean": self.image_mean,
            "image_std": self.image_std,
        }
        if self.backbone is not None:  # added later: older statistics read back unchanged
            d["backbone"] = self.backbone
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Stats:
        return cls(
            tuple(d["action_mean"]),
            tuple(d["action_std"]),
            float(d["image_mean"]),
            float(d["image_std"]),
            d.get("backbone"),
        )

    def normalise_actions(self, a: np.ndarray) -> np.ndarray:
        return ((a - np.asarray(self.action_mean)) / np.asarray(self.action_std)).astype(np.float32)

    def denormalise_actions(self, a: np.ndarray) -> np.ndarray:
        return np.asarray(a, np.float64) * np.asarray(self.action_std) + np.asarray(self.action_mean)

    def normalise_images(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.image_mean) / self.image_std).astype(np.float32)


def compute_stats(
    eps: Episodes, std_floor: float, frames: int = 64, seed: int = 0, views: tuple[str, ...] | None = None
) -> Stats:
    """Action and image statistics of ``eps`` (the train split; images of ``views`` only)."""
    if not len(eps):
        raise InputError(
            "the train split has no episodes (build episodes and splits first, or change [splits])",
            file=eps.store.table_path("episodes"),
        )
    acts = np.concatenate([eps.open(i).actions for i in eps.ids])
    std = acts.std(axis=0)
    std = np.where(std < 1e-8, 1.0, np.maximum(std, std_floor))  # a constant dimension (one side only) keeps its scale
    rng = np.random.default_rng(seed)
    px = []
    for _ in range(frames):
        ep = eps.open(eps.ids[int(rng.integers(len(eps)))])
        sel = [ep.views.index(v) for v in views] if views else slice(None)
        px.append(ep.images_at(int(rng.integers(ep.steps)))[sel].ravel()[::7])
    px = np.concatenate(px)
    return Stats(tuple(acts.mean(axis=0).tolist()), tuple(std.tolist()), float(px.mean()), float(max(px.std(), 1e-3)))


def dataset_digest(store: Store, split: str, corrections: tuple[str, ...] = (), ids: list[str] | None = None) -> str:
    """sha256 of the episodes (id, key) of a split (or of its episodes ``ids``), corrections
    included: what a checkpoint was trained on."""
    eps = Episodes(store, split=split, corrections=list(corrections))
    text = json.dumps([[i, eps.rows[i]["key"]] for i in (eps.ids if ids is None else sorted(ids))])
    return hashlib.sha256(text.encode()).hexdigest()


def subject_share(eps: Episodes, share: float, seed: int) -> list[str]:
    """The ids of ``eps`` whose subjects are the ``share`` of its subjects (at least one) with the
    lowest sha256(seed/subject) draws: nested, a smaller share is a subset of a larger one."""
    if share >= 1.0:
        return list(eps.ids)
    subjects = sorted({r["subject"] for r in eps.rows.values()})
    ranked = sorted(subjects, key=lambda s: hashlib.sha256(f"{seed}/{s}".encode()).hexdigest())
    keep = set(ranked[: max(1, math.ceil(share * len(subjects)))])
    return [i for i in eps.ids if eps.rows[i]["subject"] in keep]


KEEP_OPEN = 4096  # episodes a dataset keeps open per worker (zarr handles and a few small arrays each)


def held(acts: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A window (H, A) with its mask of real steps (H,), a prefix, -> the window with every step
    past the last real one holding that one (the episode's or the label's final stop), and all
    steps real (module docstring). A window with no real step is returned as it is."""
    n = int(np.count_nonzero(mask))
    if n == 0 or n == len(mask):
        return acts, mask
    out = np.array(acts, copy=True)
    out[n:] = out[n - 1]
    return out, np.ones_like(mask)


class ChunkDataset(torch.utils.data.Dataset):
    """``samples`` random windows of one split per epoch. Index k stands for window
    i = k mod samples of epoch e = k // samples, drawn from a generator seeded by
    (seed, e, i): any worker layout gives the same data."""

    def __init__(
        self,
        store_root: str,
        split: str,
        views: tuple[str, ...],
        chunk: int,
        stats: Stats,
        samples: int,
        seed: int = 0,
        episodes: list[str] | None = None,
        augment: AugmentConfig | None = None,
        corrections: tuple[str, ...] | None = None,
        phase_weights: tuple[float, float, float] | None = None,
    ):
        self.store_root, self.split, self.views, self.chunk = store_root, split, tuple(views), chunk
        self.stats, self.samples, self.seed = stats, samples, seed
        w = None if phase_weights is None else np.asarray(phase_weights, np.float64)
        self.phase_weights = None if w is None or np.all(w == w[0]) else w  # equal: uniform steps, the same draws
        self.augment = augment if augment is not None and augment.on else None
        self.corrections = list(corrections or ())
        eps = Episodes(store_root, split=split, corrections=self.corrections)
        self.ids = list(episodes) if episodes is not None else eps.ids
        if not self.ids:
            raise InputError(f"no episodes in split {split!r}", file=eps.store.table_path("episodes"))
        first = eps.open(self.ids[0])
        missing = [v for v in self.views if v not in first.views]
        if missing:
            raise InputError(
                f"the episodes have views {first.views}; the model wants {list(self.views)} (missing {missing})",
                file=eps.store.table_path("episodes"),
            )
        self.view_index = [first.views.index(v) for v in self.views]
        self.steps = {i: int(eps.rows[i]["steps"]) for i in self.ids}
        self._eps: Episodes | None = None  # opened in each worker
        self._augment_rng = np.random.default_rng([seed, 1])  # replaced per sample by __getitem__
        self._axes: dict[str, np.ndarray] = {}  # each episode's scanner_axes

    def __len__(self) -> int:
        return self.samples

    def draw(self, k: int) -> tuple[str, int]:
        """The (episode, step) of window index k: an episode uniformly, then a step uniformly, or
        with ``phase_weights`` with probability proportional to the weight of its phase (uniformly
        in an episode whose steps all weigh 0)."""
        epoch, i = divmod(int(k), self.samples)
        rng = np.random.default_rng([self.seed, epoch, i])
        eid = self.ids[int(rng.integers(len(self.ids)))]
        if self.phase_weights is None:
            return eid, int(rng.integers(self.steps[eid]))
        w = self.phase_weights[np.asarray(self.open(eid).phase, np.int64)]
        if w.sum() <= 0:
            return eid, int(rng.integers(self.steps[eid]))
        return eid, int(rng.choice(len(w), p=w / w.sum()))

    def __getitem__(self, i: int) -> dict:
        eid, t = self.draw(i)
        epoch, i = divmod(int(i), self.samples)
        self._augment_rng = np.random.default_rng([self.seed, epoch, i, 1])  # its own stream: windows unchanged
        return self.item(eid, t)

    def open(self, eid: str):
        """The episode, from this worker's own lazily opened ``Episodes``, which keeps up to
        ``KEEP_OPEN`` of them open (with their actions, matrices and labels read), so that a window
        of an episode already seen reads no metadata again (with ``Episodes``' default of 16, each
        window of a 684-episode split reopened its episode: 8 ms a window against 0.01 ms kept,
        which on 2 cores took about half of a cached ACT epoch)."""
        if self._eps is None:
            self._eps = Episodes(
                self.store_root, split=self.split, corrections=self.corrections, cache=min(len(self.ids), KEEP_OPEN)
            )
        return self._eps.open(eid)

    def observation(self, ep, t: int) -> dict:
        """The inputs at step t: the model's views (augmented when training with ``[augment]``),
        normalised, the side and the treated level's index (``level``: ``procedure_index``: T1 0 ... L5 16);
        ``shifts`` (V, 2): each view's in-plane shift (du, dv) in pixels."""
        images, shifts = augment_views(
            ep.images_at(t)[self.view_index], self.augment, self._augment_rng, self.scanner_axes(ep)
        )
        return {
            "images": torch.from_numpy(self.stats.normalise_images(images)),
            "side": torch.tensor(int(ep.actions[0, 10]), dtype=torch.long),
            "level": torch.tensor(procedure_index(ep.attrs["level"]), dtype=torch.long),
            "shifts": shifts,
        }

    def scanner_axes(self, ep) -> np.ndarray | None:
        """The model's views' pixels per mm at the planned pedicle's midpoint (``augment.scanner_axes``),
        for the scanner augmentation; None when it is off. The cameras are fixed within an episode."""
        if self.augment is None or not self.augment.scanner_on:
            return None
        if ep.id not in self._axes:
            mid = 0.5 * (np.asarray(ep.attrs["entry_mm"], np.float64) + np.asarray(ep.attrs["target_mm"], np.float64))
            self._axes[ep.id] = scanner_axes(ep.projections[self.view_index], mid)
        return self._axes[ep.id]

    def item(self, eid: str, t: int) -> dict:
        ep = self.open(eid)
        acts, mask = held(*ep.window(t, self.chunk))
        obs = self.observation(ep, t)
        shifts = obs.pop("shifts")  # the actions do not depend on where a view sits
        return {
            **obs,
            "actions": torch.from_numpy(self.stats.normalise_actions(acts)),
            "mask": torch.from_numpy(mask),
            **self.extras(ep, shifts, tuple(obs["images"].shape[-2:])),
        }

    def extras(self, ep, shifts: np.ndarray, size: tuple[int, int]) -> dict:
        """What a subclass adds to a window (its views' (V, 2) shifts and (H, W) size given); nothing here."""
        return {}
