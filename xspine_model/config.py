"""Run configs (TOML): ``[model]`` and ``[train]``, frozen and validated.

``[model] kind`` picks the policy (``policies.KINDS``: ``act`` by default,
``landmarks``); the rest of ``[model]`` is that kind's ``Config``, whose
defaults are that kind's recipe (docs/policies.md). Unknown keys are errors
naming the file and the key. ``pipelines/act-paper.toml`` is the study's ACT
(``[model] preset = "study"``) and ``pipelines/act-tiny.toml`` the CI size.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from xspine_data.errors import ConfigError, closest

from .datasets.augment import AugmentConfig
from .policies.act.config import Config as ActConfig


@dataclass(frozen=True)
class TrainConfig:
    """batch, epochs, samples_per_epoch (random (episode, t) windows per
    epoch), val_samples; lr and backbone_lr (AdamW), weight_decay,
    kl_weight (beta; the study: 5), grad_clip (max gradient norm),
    schedule (cosine | constant) with warmup_steps; std_floor of the action
    normalisation; workers (data-loading processes), seed, device (auto:
    CUDA when present, else CPU); corrections : policy digests whose
    correction episodes (``xspine_model.dagger.corrections``) join the train split;
    init_from : a checkpoint whose weights and statistics the run starts from
    (DAgger's warm start; "" for a fresh network); subjects : the share of the
    train split's subjects trained on (1: all; less: a learning curve's point,
    the subjects with the lowest sha256(seed/subject) draws, so a smaller
    share is a subset of a larger one); keep : which epoch is the run's policy
    (checkpoints/best.safetensors): "val" the lowest val loss, "last" the final
    epoch (a DAgger round's choice: its val windows are the expert's states, not
    the policy's own)."""

    batch: int = 8
    epochs: int = 2000
    samples_per_epoch: int = 2048
    val_samples: int = 256
    lr: float = 1e-5
    backbone_lr: float = 1e-5
    weight_decay: float = 1e-4
    kl_weight: float = 5.0
    grad_clip: float = 10.0
    schedule: str = "cosine"
    warmup_steps: int = 0
    std_floor: float = 1e-4
    workers: int = 2
    seed: int = 0
    device: str = "auto"
    corrections: tuple = ()
    init_from: str = ""
    subjects: float = 1.0
    keep: str = "val"
    phase_weights: tuple = (1.0, 1.0, 1.0)

    def __post_init__(self):
        object.__setattr__(self, "corrections", tuple(self.corrections))
        for d in self.corrections:
            if not (isinstance(d, str) and len(d) == 64 and all(c in "0123456789abcdef" for c in d)):
                raise ConfigError(f"Expected train corrections as sha256 policy digests. Got {d!r} instead.")
        if isinstance(self.subjects, bool) or not isinstance(self.subjects, (int, float)) or not 0 < self.subjects <= 1:
            raise ConfigError(f"Expected train subjects as a share in (0, 1]. Got {self.subjects!r} instead.")
        object.__setattr__(self, "subjects", float(self.subjects))
        if not isinstance(self.init_from, str):
            raise ConfigError(f"Expected train init_from as a checkpoint path. Got {self.init_from!r} instead.")
        for name in ("batch", "epochs", "samples_per_epoch", "val_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"Expected a whole number >= 1 for train {name}. Got {v!r} instead.")
        for name in ("lr", "backbone_lr", "weight_decay", "kl_weight", "grad_clip", "std_floor"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise ConfigError(f"Expected a non-negative number for train {name}. Got {v!r} instead.")
            object.__setattr__(self, name, float(v))
        for name in ("seed", "warmup_steps", "workers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"Expected a whole number >= 0 for train {name}. Got {v!r} instead.")
        if self.keep not in ("val", "last"):
            raise ConfigError(f'Expected train keep = "val" or "last". Got {self.keep!r} instead.')
        w = self.phase_weights

        def weight(x) -> bool:
            return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x >= 0

        if not isinstance(w, (list, tuple)) or len(w) != 3 or not all(map(weight, w)) or sum(w) <= 0:
            raise ConfigError(
                "Expected train phase_weights as 3 non-negative numbers (navigation, orientation, insertion) "
                f"with a positive sum. Got {w!r} instead."
            )
        object.__setattr__(self, "phase_weights", tuple(float(x) for x in w))
        if self.schedule not in ("cosine", "constant"):
            raise ConfigError(f'Expected schedule = "cosine" or "constant". Got {self.schedule!r} instead.')
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"Expected device = auto, cpu or cuda. Got {self.device!r} instead.")


@dataclass(frozen=True)
class RunConfig:
    """name; model : the policy kind's config (``policies.act.Config`` for ACT); train; augment : the training
    images' augmentation (``datasets.augment.AugmentConfig``, off unless the config has an ``[augment]`` table)."""

    name: str = "act"
    model: object = field(default_factory=lambda: ActConfig(preset="study"))  # the recipe needs a backbone
    train: TrainConfig = field(default_factory=TrainConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["model"]["views"] = list(self.model.views)
        d["train"]["corrections"] = list(self.train.corrections)
        d["train"]["phase_weights"] = list(self.train.phase_weights)
        d["augment"] = self.augment.to_dict()
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict, source: str = "<dict>") -> RunConfig:
        from .policies import kind_module

        known = {"name", "model", "train", "augment"}
        extra = set(d) - known
        if extra:
            hint = "".join(closest(k, known) for k in sorted(extra))
            raise ConfigError(f"{source}: unknown key(s) {sorted(extra)}. Expected {sorted(known)}.{hint}")
        parts = {}
        try:
            model_kind = kind_module(d.get("model", {}).get("kind", "act")).Config
        except ConfigError as e:
            raise ConfigError(f"{source}: [model] {e}") from None
        for key, kind in (("model", model_kind), ("train", TrainConfig), ("augment", AugmentConfig)):
            table = d.get(key, {})
            if key == "augment":  # TOML arrays -> the config's (lo, hi) pairs
                table = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
            if hasattr(kind, "migrate"):  # switches removed since, at the values kept (a run's record)
                try:
                    table = kind.migrate(table)
                except ConfigError as e:
                    raise ConfigError(f"{source}: {e}") from None
            names = {f.name for f in dataclasses.fields(kind)}
            bad = set(table) - names
            if bad:
                hint = "".join(closest(k, names) for k in sorted(bad))
                raise ConfigError(
                    f"{source}: [{key}] unknown key(s) {sorted(bad)}. Expected some of {sorted(names)}.{hint}"
                )
            try:
                parts[key] = kind(**table)
            except (ConfigError, TypeError) as e:
                raise ConfigError(f"{source}: [{key}] {e}") from None
        return cls(name=str(d.get("name", "act")), **parts)


def load_config(path: str | Path) -> RunConfig:
    """A run config from its TOML file."""
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"Expected a config file. Got {p}, which does not exist.")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e}).") from None
    return RunConfig.from_dict(data, str(p))
