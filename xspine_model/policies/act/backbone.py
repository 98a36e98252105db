"""A trained landmark run as ACT's image encoder: a backbone pretrained on the store's own labels.

ACT's recipe starts its ResNet18 from ImageNet; radiographs of a cannula in a spine are far from
ImageNet, and on two cores a ResNet trained from scratch inside ACT learns the phase-typical
motion and no geometry. A landmark run (``policies.landmarks``) has already learned, from labels
the store gives for free (the stored poses and plan projected through the stored matrices), to
find the tip, the shaft and the planned entry and target in every view. Its detector is reused:

- image tokens: the detector's conditioned bottleneck (8 w channels at 1/16 of the view),
  averaged over 2 x 2 cells to the ResNet's 1/32 (16 tokens per 128 px view: the geometry is in
  the landmark tokens, and a quarter of the tokens makes a training step about twice as fast);
- landmark tokens: its read-out per view and landmark, the soft-argmax position (sub-pixel),
  the visibility probability and the heatmap's spread, with the run's level prior applied as
  the landmark policy applies it.

``describe`` records what the backbone is in ACT's statistics (the run's model config and
statistics, its checkpoint and the file's sha256), so an ACT checkpoint rebuilds the detector
without the landmark run and carries its weights; ``load_weights`` fills a fresh ACT's detector
from the run, refusing a checkpoint that changed since ``describe`` read it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from torch import nn

from xspine_data.errors import ConfigError

from ..landmarks import Config as LandmarkConfig
from ..landmarks import Detector, K, log_prior, soft_argmax, spread
from ..landmarks import Stats as LandmarkStats
from ..landmarks.config import LEVELS
from ..landmarks.detector import conditioning, with_level_film
from ..weights import read


def checkpoint_path(backbone: str) -> Path:
    """The checkpoint a ``[model] backbone`` names: a run folder's best checkpoint, or the file."""
    p = Path(backbone)
    path = p / "checkpoints" / "best.safetensors" if p.is_dir() else p
    if not path.is_file():
        raise ConfigError(f"Expected model backbone as a landmark run folder or checkpoint. Got {p}: no {path}.")
    return path


def _read(backbone: str):
    """(checkpoint path, the run's model config, its statistics, the detector's tensors), from the
    file itself (``policies.weights``): policies sit below training, whose checkpoint module
    builds policies of any kind."""
    path = checkpoint_path(backbone)
    meta, tensors = read(path)
    if meta.get("kind") != "landmarks":
        raise ConfigError(f"{path}: a {meta.get('kind')!r} checkpoint; ACT's backbone must be a landmark run")
    try:
        d = json.loads(meta["model"])
        cfg = LandmarkConfig(**LandmarkConfig.migrate({**d, "views": tuple(d["views"])}, str(path)))
        stats = LandmarkStats.from_dict(json.loads(meta["stats"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{path}: damaged metadata ({e})") from None
    detector = {k.removeprefix("detector."): v for k, v in tensors.items() if k.startswith("detector.")}
    return path, cfg, stats, detector


def describe(backbone: str, views: tuple[str, ...]) -> dict:
    """What ``Stats.backbone`` records of the landmark run ``backbone`` (see the module docstring).
    ACT's views must be among the run's: a view-ablated ACT (AP only, say) runs the detector on
    its views alone, each with the run's conditioning for that view."""
    path, cfg, stats, _ = _read(backbone)
    missing = [v for v in views if v not in cfg.views]
    if missing:
        raise ConfigError(
            f"{path}: the landmark run sees views {list(cfg.views)}; ACT's [model] views "
            f"{list(views)} include {missing}, which it was never trained on"
        )
    return {
        "model": {**cfg.__dict__, "views": list(cfg.views)},
        "stats": stats.to_dict(),
        "checkpoint": str(path),
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
    }


class LandmarkBackbone(nn.Module):
    """The detector of a landmark run, rebuilt from ``describe``'s record ``info``, run on ACT's
    ``views`` (the run's or some of them)."""

    def __init__(self, info: dict, views: tuple[str, ...]):
        super().__init__()
        d = info["model"]
        self.cfg = LandmarkConfig(**LandmarkConfig.migrate({**d, "views": tuple(d["views"])}))
        self.views = tuple(views)
        self.register_buffer(
            "view_index", torch.tensor([self.cfg.views.index(v) for v in self.views]), persistent=False
        )
        self.stats = LandmarkStats.from_dict(info["stats"])
        self.detector = Detector(self.cfg)
        self.out_channels = 8 * self.cfg.width
        self.detector.requires_grad_(False)  # frozen: the recipe's cache and memory read its outputs as trained
        self._prior: dict = {}  # (heatmap shape, device) -> (2 sides, levels + 1, V, K, h, w) log prior

    def prior(self, shape: tuple[int, ...], device) -> torch.Tensor | None:
        """The level prior's log on heatmaps of ``shape`` (V, K, h, w), (2 sides, len(LEVELS), V, K, h,
        w): per treated level (the level's prior where the run's statistics have it, else the pooled
        one); None without a prior."""
        if not (self.stats.prior and self.cfg.prior_widen > 0):
            return None
        key = (tuple(shape), str(device))
        if key not in self._prior:
            h, w = shape[-2:]

            def one(side: int, level: str) -> torch.Tensor:
                prior = self.stats.prior_of(side, level) or {}
                return log_prior(prior, self.views, K, h, w, self.cfg.stride, self.cfg.prior_widen)

            self._prior[key] = torch.stack([torch.stack([one(s, lv) for lv in LEVELS]) for s in (0, 1)]).to(
                device=device, dtype=torch.float32
            )
        return self._prior[key]

    def forward(self, images: torch.Tensor, side: torch.Tensor, level: torch.Tensor | None = None):
        """images (B, V, H, W) normalised as the landmark run normalised them, side (B,), level (B,) the
        treated level's index (``LEVELS``) ->
        features (B, V, C, h', w'), landmark pixels (B, V, K, 2), visibility (B, V, K) and
        heatmap spread in pixels (B, V, K)."""
        b, v, h, w = images.shape
        if level is None:
            raise ValueError("the backbone's detector is conditioned on the treated level; none given")
        cond, lcond = conditioning(self.view_index, side, level)
        with torch.no_grad():  # frozen: ACT trains on its outputs, never into it
            heat, vis, feats = self.detector.encode(images.reshape(b * v, 1, h, w), cond, lcond)
            heat = heat.unflatten(0, (b, v))
            prior = self.prior(heat.shape[1:], heat.device)
            if prior is not None:
                heat = heat + prior[side, level]
            s = self.cfg.stride
            return (
                feats.unflatten(0, (b, v)),
                soft_argmax(heat, s),
                torch.sigmoid(vis).unflatten(0, (b, v)),
                spread(heat, s),
            )


def load_weights(backbone: LandmarkBackbone, info: dict) -> None:
    """Fill ``backbone`` with the weights of the run ``info`` records; refused when its checkpoint
    changed since (its sha256)."""
    path = Path(info["checkpoint"])
    if not path.is_file() or hashlib.sha256(path.read_bytes()).hexdigest() != info["sha256"]:
        raise ConfigError(f"{path}: the backbone checkpoint is missing or changed since the statistics read it")
    backbone.detector.load_state_dict(with_level_film(_read(str(path))[3]))
