"""ACT (Zhao et al. 2023) for bi-plane X-ray cannula guidance, as the study uses it.

Inputs per query: V single-channel images (the configured views) and the
target side (0 left, 1 right) as a conditioning input: the crops already
show the level, but both pedicles of it, so the side tells the policy which
one to go for. Output: a chunk of H actions (H, 11), normalised.

Two networks (``[model] preset``, ``config.Config``):

- The recipe (the default): a trained landmark run's frozen detector
  (``[model] backbone``, ``backbone.py``), pretrained on the store's own
  labels, whose bottleneck gives the image tokens and whose read-out of the
  landmarks gives a token per view and one of all views; per view a camera
  token of its calibration, the rotation, intrinsics and source distance of
  its projection matrix (``tokens.py``); where the views see two directions
  a geometry token, the detected landmarks triangulated through the matrices
  and seen in the cannula's frame, with a running memory of the entry and
  target (``geometry.py``, ``memory.py``), added to every decoder query and
  framing the head's moves; a motion check on the tip's sightings
  (``sightings.py``). Trained from the detector's cached outputs (``cache.py``).
- The study's ACT (``preset = "study"``): one ResNet18 (``resnet.py``,
  GroupNorm) shared by all views.

Either way each view's (h, w) feature map is projected to ``hidden``, given
the same 2-D sine position code and a learned view embedding (ACT had none,
so its cameras were told apart by content alone).
- Encoder: the image (landmark, camera, geometry) tokens plus a latent token
  and a side token, a transformer encoder (pre-norm).
- Decoder: H learned queries attending to the encoder's memory, exactly
  ``decoder_layers`` layers, each one's output feeding the next and the
  last one's feeding the action head (ACT's original ran 7 and kept the
  first; nothing here is computed and then ignored).
- CVAE (training only): a transformer encoder over [CLS, side, a_1..a_H]
  (padded steps masked out) gives mu, log var of the latent z; z = mu +
  sigma eps is projected into the latent token. At inference z = 0.
- Loss: L1 over the valid steps only (divided by their count, not by H:
  ACT's mean over padding dilutes the loss) + kl_weight x KL(q(z) || N(0, I)),
  the KL summed over latent dimensions and averaged over the batch.
"""

from __future__ import annotations

from dataclasses import replace

from xspine_data.dataset import Episodes
from xspine_data.errors import ConfigError

from ...datasets.windows import Stats, compute_stats
from . import cache
from .backbone import LandmarkBackbone, describe, load_weights
from .config import Config
from .dataset import ActDataset
from .model import ACT, act_loss, sine_1d, sine_2d
from .tokens import camera_features

Policy = ACT  # the kind interface's name (``policies.KINDS``)

__all__ = [
    "ACT", "ActDataset", "Config", "LandmarkBackbone", "Policy", "Stats", "act_loss", "camera_features", "dataset",
    "initialise", "prepare", "sine_1d", "sine_2d", "train_stats",
]  # fmt: skip


def train_stats(eps, cfg) -> Stats:
    """Action and image statistics of the train episodes (``cfg``: the run config). With a landmark
    backbone the images are normalised as that run normalised them, and the statistics record
    the backbone (``backbone.describe``)."""
    stats = compute_stats(eps, cfg.train.std_floor, seed=cfg.train.seed, views=cfg.model.views)
    if not cfg.model.recipe:
        return stats
    info = describe(cfg.model.backbone, cfg.model.views)
    return replace(stats, image_mean=info["stats"]["image_mean"], image_std=info["stats"]["image_std"], backbone=info)


def initialise(model: ACT, cfg) -> None:
    """A fresh run's start (``training.train`` calls it for runs neither resumed nor warm-started):
    the recipe's landmark backbone's trained weights."""
    if cfg.model.recipe:
        load_weights(model.backbone, model.stats.backbone)


def dataset(
    store_root: str,
    split: str | None,
    cfg,
    stats: Stats,
    samples: int,
    seed: int,
    ids: list[str],
    training: bool = False,
) -> ActDataset:
    """Training windows: images (the recipe's: the cached detector outputs, ``prepare``), the action
    chunk and its mask, the side (and the recipe's views' calibrations, with its geometry their
    matrices and the running memory); ``training``: the training set, with the run config's
    ``[augment]`` and ``[train] corrections``."""
    views, chunk = cfg.model.views, cfg.model.chunk
    return ActDataset(
        store_root,
        split,
        views,
        chunk,
        stats,
        samples,
        seed,
        ids,
        cfg.augment if training else None,
        cfg.train.corrections if training else None,
        cfg.train.phase_weights if training else None,
        cameras=cfg.model.recipe,
        projections=cfg.model.geometry,
    )


def prepare(model: ACT, cfg, train_ds: ActDataset, val_ds: ActDataset | None, progress: bool = True) -> None:
    """Before training (``training.train`` calls it): for the recipe, run the frozen detector once
    over every episode the windows draw from (``cache.build``: the train episodes, and the val
    episodes of its fixed windows) and have both datasets read the cache."""
    if not cfg.model.recipe:
        return
    if cfg.augment.on:
        raise ConfigError(
            "Expected no [augment] with ACT's recipe (its windows read the frozen detector's outputs "
            "cached per stored frame, which an augmented image would not have)."
        )
    for ds, ids in ((train_ds, train_ds.ids), (val_ds, None)):
        if ds is None:
            continue
        ids = sorted({ds.draw(k)[0] for k in range(len(ds))}) if ids is None else ids
        eps = Episodes(ds.store_root, split=ds.split, corrections=ds.corrections)
        root = cache.build(model.backbone, model.stats, eps, ids, progress)
        keys = {i: eps.rows[i]["key"] for i in ids}
        ds.reader = cache.Reader(
            root, keys, ds.views, model.stats.backbone["sha256"], memory=cfg.model.geometry,
            ghosts=model.backbone.cfg.vis_threshold,
        )  # fmt: skip
