"""ACT's ``[model]`` table (``kind = "act"``): the recipe by default, the study's ACT as the
preset ``"study"`` (``pipelines/act-paper.toml``); ``pipelines/act-tiny.toml`` is the CI size."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from xspine_data.config import VIEW_NAMES, canonical_views
from xspine_data.errors import ConfigError
from xspine_data.motion import ACTION_DIM

from ..ensemble import ACT_M

#: each preset's defaults of the sizes and rollout settings a config leaves out
PRESETS = {
    "recipe": dict(hidden=128, feedforward=512, heads=4, encoder_layers=2, decoder_layers=1, vae_layers=2,
                   latent=32, chunk=20, dropout=0.1, ensemble_m=-0.3, probe_mm=40.0),
    "study": dict(backbone_width=64, hidden=512, feedforward=3200, heads=8, encoder_layers=4, decoder_layers=1,
                  vae_layers=4, latent=32, chunk=20, dropout=0.1, ensemble_m=ACT_M, probe_mm=0.0),
}  # fmt: skip

#: switches removed on 2026-12-24 (issue 44): the recipe has each of them on, the study's ACT each off
#: (the geometry's only where the views see two directions); docs/policies.md, "Removed variants"
REMOVED = (
    "freeze_backbone", "landmark_tokens", "camera_tokens", "geometry_tokens", "geometry_queries",
    "geometry_directions", "geometry_memory", "geometry_shaft_ray", "geometry_actions", "backbone_cache",
    "motion_check",
)  # fmt: skip
_GEOMETRY = {k for k in REMOVED if k.startswith("geometry_")}


def _two_directions(views) -> bool:
    return any(v.startswith("ap") for v in views) and any(v.startswith("lat") for v in views)


@dataclass(frozen=True)
class Config:
    """preset : "recipe" (the default) or "study". Either names the network; the sizes and the
        rollout settings a config leaves out are the preset's (``PRESETS``).

        "recipe": ACT on a trained landmark run's frozen detector (``backbone``, required), chosen
        on val (docs/results.md) and the only variant kept of it. Its encoder's memory holds, beside
        the detector's image tokens, a token per view of the detector's read-out of each landmark
        (sub-pixel position, visibility, the heatmap's spread, with the run's level prior), one of
        all views' read-outs and calibrations, and per view a token of its calibration
        (``policies.act.tokens``). Where the views see two directions (an AP and a LAT), one more
        token holds what the detected landmarks mean in 3-D, in the cannula's frame
        (``policies.act.geometry``): triangulated through the views' matrices, a shaft point that
        one direction sees put on its ray, the entry and target also averaged over the rollout's
        frames so far (``policies.act.memory``), with the unit directions of the step to the entry
        and of the turn onto the axis. That token is added to every decoder query, and the head
        predicts each translation and turn in frames built from it (``geometry.action_frames``).
        A tip sighting that stays put while the commands drive the cannula is a ghost and counts
        as unseen (``policies.act.sightings``). Training reads the frozen detector's outputs cached
        once per stored frame (``policies.act.cache``), so it takes no ``[augment]``.

        "study": the study's ACT (Zhao et al. 2023 as the study trains it): a ResNet18 trained
        from scratch (``backbone_width``), image tokens only, ACT's sizes and ensembler.
    views : input views (subset of ap, lat, ap-crop, lat-crop; the ablations). A recipe on views
        of one direction (AP only, LAT only: the study's ablations) cannot triangulate and has no
        geometry token.
    backbone : the recipe's landmark run (its folder, whose best checkpoint is taken, or a
        checkpoint file), trained on the same store (``policies.act.backbone``); ACT's views must be
        among the run's. "" with the study's preset.
    backbone_width : the study's ResNet18 base width (64: the standard network).
    hidden, feedforward, heads : transformer sizes; encoder_layers,
    decoder_layers, vae_layers : depths (one decoder layer: ACT's original
    computed 7 and used only the first's output; here every layer computed is used).
    latent : CVAE latent size; chunk : actions predicted per query (H).
    dropout : transformer dropout.
    ensemble_m : the temporal ensembler's weight exp(-m i), i = 0 the oldest prediction, that
        this policy's rollouts use (``xspine-model eval``, the DAgger corrections, real X-rays)
        unless told another (``--ensemble-m``): ACT's 0.01 in the study's preset, which gives a
        step's oldest predictions the most weight; -0.3 in the recipe, the newest the most (chosen
        on val: 93.8 % acceptable after the DAgger round against 82.3 % with 0.01, docs/results.md).
    probe_mm : while an AP or a LAT view fails to see the tip (the detector's visibility at most
        the landmark run's ``vis_threshold``, ghosts aside), until both have seen it for 8 frames
        in a row, each query's chunk advances along the cannula's own shaft by half the expert's
        largest navigation step instead of the network's prediction, up to this far in a
        rollout. A start points into the patient (on the cohort's train episodes whose tip
        starts in no view, the shaft points 4-53 deg from the entry, and so does the expert's
        first move), and one direction does not place the tip in 3-D: every val rollout that
        the recipe before this option left uninserted started with the tip out of one
        direction's views or all of them. The landmark policy's ``probe_mm``; 0 turns it off
        (the study's preset). Needs ``backbone``. A rollout setting: a DAgger start takes the run
        config's.
    stop_mm, stop_deg, stop_steps : ACT's own stop. Every episode ends in a stop, an action with
        no motion, and ACT learns it as it learns every other action: once ``stop_steps`` actions
        in a row that the rollout executed in the insertion phase each move the tip at most
        ``stop_mm`` and turn it at most ``stop_deg``, ACT says it is done (``ACT.done``) and the
        rollout ends. It reads only its own commands, never the plan or the pose; ``stop_steps =
        0`` never stops (the rollout then runs to its step budget). Rollout settings, chosen on
        val (docs/results.md, "ACT's stop chosen"): 0.4 mm, 0.1 deg, 3 steps.
    check_shots : ask for a bi-plane shot only where ACT's own chunk says it needs one
        (``ACT.wants_shot``): at its start, where the chunk it executes open-loop predicts a phase
        change (the phase flags are learned from the expert's labels, so the network says where
        navigation and orientation end), and when that chunk has run out. In between it executes
        the chunk's rest. A rollout setting (false: a shot at every query; ``xspine-model eval
        --shot-mode checks`` turns it on for a trained run, a DAgger config's ``[model]`` for its
        corrections)."""

    kind: str = "act"
    preset: str = "recipe"
    views: tuple = VIEW_NAMES
    backbone: str = ""
    backbone_width: int | None = None
    hidden: int | None = None
    feedforward: int | None = None
    heads: int | None = None
    encoder_layers: int | None = None
    decoder_layers: int | None = None
    vae_layers: int | None = None
    latent: int | None = None
    chunk: int | None = None
    dropout: float | None = None
    action_dim: int = ACTION_DIM
    ensemble_m: float | None = None
    probe_mm: float | None = None
    stop_mm: float = 0.4
    stop_deg: float = 0.1
    stop_steps: int = 3
    check_shots: bool = False
    #: settings of the rollout, not of the network: a warm start (a DAgger start too) may change them
    ROLLOUT_ONLY: ClassVar[tuple[str, ...]] = (
        "ensemble_m", "probe_mm", "stop_mm", "stop_deg", "stop_steps", "check_shots",
    )  # fmt: skip

    @property
    def recipe(self) -> bool:
        """The recipe's network (a landmark run's detector and its tokens), not the study's."""
        return self.preset == "recipe"

    @property
    def geometry(self) -> bool:
        """The recipe's geometry token (and what reads it): its views see two directions."""
        return self.recipe and _two_directions(self.views)

    @classmethod
    def migrate(cls, table: dict, source: str = "") -> dict:
        """A ``[model]`` table, or a run's recorded one, with the switches removed on 2026-12-24
        (``REMOVED``) taken out where they hold what the recipe or the study's preset always has, so
        runs made before load as they were trained; another value is refused in one line."""
        table = dict(table)
        present = [k for k in REMOVED if k in table]
        if not present:
            return table
        preset = table.get("preset") or ("recipe" if table.get("backbone") else "study")
        table["preset"] = preset
        two = _two_directions(table.get("views", VIEW_NAMES))
        for k in present:
            v = table.pop(k)
            keep = preset == "recipe" and (two or k not in _GEOMETRY)
            if k == "backbone_cache" and preset == "recipe":
                keep = v  # the recipe always trains from the cache; either value read the same inputs
            if v is not keep:
                where = f"{source}: " if source else ""
                raise ConfigError(
                    f"{where}[model] {k} = {str(v).lower()} is a variant removed on 2026-12-24: ACT's {preset} "
                    f'always has {k} = {str(keep).lower()} (docs/policies.md, "Removed variants"). Drop the key '
                    "(a run trained with it needs xspine before that date)."
                )
        if preset == "recipe":
            table.pop("backbone_width", None)  # recorded by runs before the presets; the recipe has no ResNet
        return table

    def __post_init__(self):
        if self.kind != "act":
            raise ConfigError(f'Expected kind = "act" for ACT\'s model config. Got {self.kind!r} instead.')
        if self.preset not in PRESETS:
            raise ConfigError(
                f"Expected model preset = {' or '.join(map(repr, PRESETS))}. Got {self.preset!r} instead."
            )
        object.__setattr__(self, "views", canonical_views(self.views, "model views"))
        if not isinstance(self.backbone, str):
            raise ConfigError(f"Expected model backbone as a landmark run folder or checkpoint. Got {self.backbone!r}.")
        if self.recipe and not self.backbone:
            raise ConfigError(
                "Expected model backbone (a landmark run trained on the same store, e.g. "
                "\"runs/landmarks\") for ACT's recipe, which reads that run's detector. Got none "
                '(train one with pipelines/landmarks.toml, or set preset = "study" for the study\'s ACT).'
            )
        if not self.recipe and self.backbone:
            raise ConfigError(
                f'Expected no model backbone with preset = "study" (a ResNet18 trained from scratch). '
                f'Got {self.backbone!r} (the recipe, preset = "recipe", reads a landmark run).'
            )
        if self.recipe and self.backbone_width is not None:
            raise ConfigError(
                "Expected no model backbone_width with the recipe (it sizes the study's ResNet18; the "
                f"recipe's image encoder is the landmark run's detector). Got {self.backbone_width!r}."
            )
        for name, value in PRESETS[self.preset].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        sizes = [("hidden", 8), ("feedforward", 8), ("heads", 1), ("encoder_layers", 1), ("decoder_layers", 1),
                 ("vae_layers", 1), ("latent", 1), ("chunk", 1)]  # fmt: skip
        sizes += [] if self.recipe else [("backbone_width", 4)]
        for name, lo in sizes:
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
        if not isinstance(self.check_shots, bool):
            raise ConfigError(f"Expected model check_shots as true or false. Got {self.check_shots!r} instead.")
        if self.probe_mm > 0 and not self.recipe:
            raise ConfigError(
                'Expected model probe_mm = 0 with preset = "study" (the probe reads the recipe\'s '
                f"detector, which says whether a view sees the tip). Got {self.probe_mm:g}."
            )
        if self.hidden % self.heads:
            raise ConfigError(f"Expected hidden divisible by heads. Got {self.hidden} and {self.heads} instead.")
        d = self.dropout
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0.0 <= float(d) < 1.0:
            raise ConfigError(f"Expected dropout in [0, 1). Got {d!r} instead.")
        object.__setattr__(self, "dropout", float(d))
        if self.action_dim != ACTION_DIM:
            raise ConfigError(
                f"Expected action_dim = {ACTION_DIM} (the episode stores' actions). Got {self.action_dim} instead."
            )
