"""ACT's ``[model]`` table (``kind = "act"``): the study's / ACT's sizes by default
(``pipelines/act-paper.toml`` spells them out, ``pipelines/act-tiny.toml`` is the CI size)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from xspine_data.config import VIEW_NAMES, canonical_views
from xspine_data.errors import ConfigError
from xspine_data.motion import ACTION_DIM

from ..ensemble import ACT_M


@dataclass(frozen=True)
class Config:
    """views : input views (subset of ap, lat, ap-crop, lat-crop; the ablations).
    backbone_width : ResNet18 base width (64: the standard network).
    hidden, feedforward, heads : transformer sizes; encoder_layers,
    decoder_layers, vae_layers : depths (one decoder layer: ACT's original
    computed 7 and used only the first's output; here every layer computed is used).
    latent : CVAE latent size; chunk : actions predicted per query (H).
    dropout : transformer dropout.
    backbone : a trained landmark run (its folder, whose best checkpoint is taken, or a
        checkpoint file) whose detector is ACT's image encoder instead of a ResNet18 trained from
        scratch: a backbone pretrained on the store's own free labels (``policies.act.backbone``);
        "" for the ResNet18. ACT's views must be among the run's (a view ablation runs the
        detector on its own views only).
    freeze_backbone : keep that detector's weights as trained (its features are computed
        without gradients; on two cores the cheap and the stable choice); false fine-tunes it
        at ``[train] backbone_lr``. Needs ``backbone``.
    landmark_tokens : tokens of the detector's read-out of each landmark (tip, shaft, entry,
        target) in each view: sub-pixel position, visibility probability and the heatmap's spread
        (its confidence), with the landmark run's level prior; one token per view (a two-layer
        MLP of its landmarks) and one of all views together (with their calibration when
        ``camera_tokens``). Needs ``backbone``.
    camera_tokens : per view a token of its projection matrix (``policies.act.tokens``: the
        view's rotation, intrinsics and source distance), so ACT can relate the views.
    geometry_tokens : one token of what the detected landmarks mean in 3-D, in the cannula's
        frame (``policies.act.geometry``): each landmark triangulated through the views'
        matrices, the entry and target seen from the tip, the planned axis and the turn onto
        it. Needs ``backbone`` and at least one AP and one LAT view (two directions).
    geometry_queries : also add the geometry token to every decoder query, so each predicted
        step starts from the geometry instead of having to find it among the memory's tokens by
        attention alone, which two cores' training budget does not teach a DETR-style decoder
        (on the v7 val split: 6.2 % acceptable without, 35.4 % with). Needs ``geometry_tokens``.
    geometry_directions : also give the geometry token the unit directions of the step to the
        entry and of the turn onto the planned axis (``policies.act.geometry``), which the
        expert's constant-speed moves point along. Needs ``geometry_tokens``.
    geometry_memory : also give the geometry token the same features with the entry and the
        target averaged over every frame of the episode so far (``policies.act.memory``): they
        are points of the patient, fixed while the cannula moves, and one frame's triangulation
        of them is millimetres off. The policy then keeps state within a rollout (``reset``
        clears it). Training caches the frozen detector's outputs on every stored frame
        (``policies.act.cache``), so it needs ``freeze_backbone`` and no ``[augment]``.
    geometry_shaft_ray : a shaft point that one direction sees (the LAT views miss it for most
        of the approach) is put on its ray at the shaft's length from the tip, as the landmark
        controller does, instead of the linear triangulation's guess, so the cannula's frame holds
        (``geometry.shaft_on_ray``). Needs ``geometry_tokens``.
    backbone_cache : train from the frozen detector's outputs cached once per stored frame
        (``policies.act.cache``, as ``geometry_memory`` always does) instead of running the
        detector on every window's images: the same inputs up to float rounding (the cache runs
        it on batches of frames), far fewer detector passes over a run. Needs ``freeze_backbone``
        and no ``[augment]``; rollouts run the detector as always.
    geometry_actions : predict each translation and turn in frames built from the geometry token
        (``geometry.action_frames``: the first axis along the direction to the entry, or along the
        turn's axis) and rotate them into the cannula's frame, the actions' own, inside the
        model; the loss, the checkpoint and the rollout are unchanged. The network then predicts
        a length along a given direction, which L1 regression in the cannula's frame shrinks as
        the direction grows uncertain. Needs ``geometry_tokens``.
    ensemble_m : the temporal ensembler's weight exp(-m i), i = 0 the oldest prediction, that
        this policy's rollouts use (``xspine-model eval``, the DAgger corrections, real X-rays)
        unless told another (``--ensemble-m``): ACT's 0.01 by default, which gives a step's
        oldest predictions the most weight; a negative m gives the newest the most
        (``pipelines/act-actions.toml`` takes -0.3, chosen on val, docs/results.md).
    motion_check : a view's tip detection that stays on one pixel while the executed commands drive
        the cannula is a ghost (a false positive on a fixed structure), and it and later
        detections near it count as unseen: their visibility is zeroed in ACT's inputs
        (``policies.act.sightings``), in the rollout and, from each episode's executed actions, in
        the cached training windows alike. Needs ``backbone`` and the cache (``geometry_memory``
        or ``backbone_cache``: the check needs the episode's frames before the window's).
    probe_mm : while an AP or a LAT view fails to see the tip (the detector's visibility at most
        the landmark run's ``vis_threshold``, ghosts aside), until both have seen it for 8 frames
        in a row, each query's chunk advances along the cannula's own shaft by half the expert's
        largest navigation step instead of the network's prediction, up to this far in a
        rollout. A start points into the patient (on the cohort's train episodes whose tip
        starts in no view, the shaft points 4-53 deg from the entry, and so does the expert's
        first move), and one direction does not place the tip in 3-D: every val rollout that
        the recipe before this option left uninserted started with the tip out of one
        direction's views or all of them. The landmark policy's ``probe_mm``; 0 turns it off.
        Needs ``backbone``. A rollout setting: a DAgger start takes the run config's.
    stop_mm, stop_deg, stop_steps : ACT's own stop. Every episode ends in a stop, an action with
        no motion, and ACT learns it as it learns every other action: once ``stop_steps`` actions
        in a row that the rollout executed in the insertion phase each move the tip at most
        ``stop_mm`` and turn it at most ``stop_deg``, ACT says it is done (``ACT.done``) and the
        rollout ends. It reads only its own commands, never the plan or the pose; ``stop_steps =
        0`` never stops (the rollout then runs to its step budget). Rollout settings, chosen on
        val (docs/results.md, "ACT ends its own rollout")."""

    kind: str = "act"
    views: tuple = VIEW_NAMES
    backbone_width: int = 64
    hidden: int = 512
    feedforward: int = 3200
    heads: int = 8
    encoder_layers: int = 4
    decoder_layers: int = 1
    vae_layers: int = 4
    latent: int = 32
    chunk: int = 20
    dropout: float = 0.1
    action_dim: int = ACTION_DIM
    backbone: str = ""
    freeze_backbone: bool = False
    landmark_tokens: bool = False
    camera_tokens: bool = False
    geometry_tokens: bool = False
    geometry_queries: bool = False
    geometry_directions: bool = False
    geometry_memory: bool = False
    geometry_shaft_ray: bool = False
    backbone_cache: bool = False
    geometry_actions: bool = False
    motion_check: bool = False
    ensemble_m: float = ACT_M
    probe_mm: float = 0.0
    stop_mm: float = 0.1
    stop_deg: float = 0.1
    stop_steps: int = 3
    #: settings of the rollout, not of the network: a warm start (a DAgger start too) may change them
    ROLLOUT_ONLY: ClassVar[tuple[str, ...]] = ("ensemble_m", "probe_mm", "stop_mm", "stop_deg", "stop_steps")

    def __post_init__(self):
        if self.kind != "act":
            raise ConfigError(f'Expected kind = "act" for ACT\'s model config. Got {self.kind!r} instead.')
        object.__setattr__(self, "views", canonical_views(self.views, "model views"))
        for name, lo in (
            ("backbone_width", 4),
            ("hidden", 8),
            ("feedforward", 8),
            ("heads", 1),
            ("encoder_layers", 1),
            ("decoder_layers", 1),
            ("vae_layers", 1),
            ("latent", 1),
            ("chunk", 1),
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"Expected a whole number >= {lo} for model {name}. Got {v!r} instead.")
        m = self.ensemble_m  # past |m| = 10 one prediction has all the weight; past ~37 the weights overflow
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not math.isfinite(m) or abs(m) > 10:
            raise ConfigError(f"Expected model ensemble_m as a number in [-10, 10]. Got {m!r} instead.")
        object.__setattr__(self, "ensemble_m", float(m))
        p = self.probe_mm
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not math.isfinite(p) or p < 0:
            raise ConfigError(f"Expected model probe_mm as a distance >= 0 (mm). Got {p!r} instead.")
        object.__setattr__(self, "probe_mm", float(p))
        for name in ("stop_mm", "stop_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"Expected model {name} as a number >= 0. Got {v!r} instead.")
            object.__setattr__(self, name, float(v))
        k = self.stop_steps
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ConfigError(f"Expected model stop_steps as a whole number >= 0 (0: never stop). Got {k!r} instead.")
        if self.probe_mm > 0 and not self.backbone:
            raise ConfigError(
                "Expected model backbone (a landmark run, whose detector says whether a view sees the tip) "
                f"with model probe_mm = {self.probe_mm:g}. Got none."
            )
        if self.hidden % self.heads:
            raise ConfigError(f"Expected hidden divisible by heads. Got {self.hidden} and {self.heads} instead.")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ConfigError(f"Expected dropout in [0, 1). Got {self.dropout!r} instead.")
        if not isinstance(self.backbone, str):
            raise ConfigError(f"Expected model backbone as a landmark run folder or checkpoint. Got {self.backbone!r}.")
        for name in (
            "freeze_backbone",
            "landmark_tokens",
            "camera_tokens",
            "geometry_tokens",
            "geometry_queries",
            "geometry_directions",
            "geometry_memory",
            "geometry_shaft_ray",
            "backbone_cache",
            "geometry_actions",
            "motion_check",
        ):
            v = getattr(self, name)
            if not isinstance(v, bool):
                raise ConfigError(f"Expected true or false for model {name}. Got {v!r} instead.")
            if v and name != "camera_tokens" and not self.backbone:
                raise ConfigError(f"Expected model backbone (a landmark run) with model {name} = true. Got none.")
        if self.geometry_queries and not self.geometry_tokens:
            raise ConfigError("Expected model geometry_tokens = true with model geometry_queries = true. Got false.")
        for name in ("geometry_directions", "geometry_shaft_ray", "geometry_actions"):
            if getattr(self, name) and not self.geometry_tokens:
                raise ConfigError(f"Expected model geometry_tokens = true with model {name} = true. Got false.")
        if self.geometry_memory and not (self.geometry_tokens and self.freeze_backbone):
            raise ConfigError(
                "Expected model geometry_tokens = true and freeze_backbone = true with model "
                "geometry_memory = true (its training caches the frozen detector's outputs). Got "
                f"geometry_tokens = {str(self.geometry_tokens).lower()}, "
                f"freeze_backbone = {str(self.freeze_backbone).lower()}."
            )
        if self.motion_check and not (self.geometry_memory or self.backbone_cache):
            raise ConfigError(
                "Expected model geometry_memory or backbone_cache = true with model motion_check = true "
                "(its training windows need the detector's outputs on the frames before theirs, from the cache)."
            )
        if self.backbone_cache and not self.freeze_backbone:
            raise ConfigError(
                "Expected model freeze_backbone = true with model backbone_cache = true (a fine-tuned "
                "detector's outputs change every step). Got false."
            )
        if self.geometry_tokens and not (
            any(v.startswith("ap") for v in self.views) and any(v.startswith("lat") for v in self.views)
        ):
            raise ConfigError(
                f"Expected an AP and a LAT view with model geometry_tokens = true (a landmark is "
                f"triangulated from two directions). Got views {list(self.views)} instead."
            )
        if self.action_dim != ACTION_DIM:
            raise ConfigError(
                f"Expected action_dim = {ACTION_DIM} (the episode stores' actions). Got {self.action_dim} instead."
            )
