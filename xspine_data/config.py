"""Pipeline configs (TOML): one frozen, validated parameter set per stage.

A pipeline file has optional top-level ``name`` and ``description`` and one
table per stage, e.g.::

    name = "default"
    [import]
    spacing_mm = 0.5
    levels = "T1-L5"

Any key not listed here is an error that names the file and the key, before
any work starts. A stage's params (``to_dict``) are what its cache keys hash.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from .anatomy.levels import parse_levels
from .errors import ConfigError


@dataclass(frozen=True)
class ImportParams:
    """Stage ``import``.

    spacing_mm : isotropic output spacing (the study raises CT resolution so
        pedicles show in DRRs; 0.5 mm by default).
    levels : level range to keep (T1-L5 or part of it); the crop covers
        those present plus ``margin_mm``.
    ct_smooth_sigma_mm : Gaussian smoothing of the resampled CT (removes the
        slice-interpolation staircase, as the study smooths after resampling).
    mask_smooth_sigma_mm : smoothing of each resampled vertebra indicator
        before it is cut at 0.5 (label-preserving, smooth boundaries).
    air_below_hu, bone_above_hu : material thresholds (DeepDRR's defaults).
    mesh_smooth_sigma_vox : blur of the mask before marching cubes.
    """

    spacing_mm: float = 0.5
    levels: str = "T1-L5"
    margin_mm: float = 15.0
    ct_smooth_sigma_mm: float = 0.5
    mask_smooth_sigma_mm: float = 0.5
    air_below_hu: float = -800.0
    bone_above_hu: float = 350.0
    mesh_smooth_sigma_vox: float = 0.5

    def __post_init__(self):
        _coerce_floats(self)
        _positive(self, "spacing_mm", 0.1, 5.0)
        _positive(self, "margin_mm", 0.0, 200.0)
        _positive(self, "ct_smooth_sigma_mm", 0.0, 5.0)
        _positive(self, "mask_smooth_sigma_mm", 0.0, 5.0)
        _positive(self, "mesh_smooth_sigma_vox", 0.0, 3.0)
        if not self.air_below_hu < self.bone_above_hu:
            raise ConfigError(f"Expected air_below_hu < bone_above_hu. Got {self.air_below_hu} and {self.bone_above_hu} instead.")
        object.__setattr__(self, "levels", _canonical_levels(self.levels))

    @property
    def level_list(self) -> tuple[str, ...]:
        return parse_levels(self.levels)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Pipeline:
    """A whole recipe. ``source`` says where it was read from (not hashed)."""

    name: str = "default"
    description: str = ""
    import_: ImportParams = field(default_factory=ImportParams)
    source: str = "<defaults>"


_STAGES = {"import": ("import_", ImportParams)}


def load_pipeline(path: str | Path | None = None) -> Pipeline:
    """Read a pipeline TOML (``None`` or ``"default"``: the packaged default)."""
    if path is None or str(path) == "default":
        text = resources.files("xspine_data").joinpath("recipes/default.toml").read_text()
        return parse_pipeline(text, "default")
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"Expected a pipeline file. Got {p}, which does not exist.")
    return parse_pipeline(p.read_text(), str(p))


def parse_pipeline(text: str, source: str) -> Pipeline:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML ({e}).") from None
    kwargs: dict = {"source": source}
    for key, value in data.items():
        if key in ("name", "description"):
            if not isinstance(value, str):
                raise ConfigError(f"{source}: expected a string for {key!r}. Got {value!r} instead.")
            kwargs[key] = value
        elif key in _STAGES:
            attr, cls = _STAGES[key]
            kwargs[attr] = _build(cls, value, f"{source}: [{key}]")
        else:
            known = ["name", "description", *_STAGES]
            raise ConfigError(f"{source}: unknown pipeline key {key!r}. Expected one of {known}.")
    return Pipeline(**kwargs)


def _build(cls, table, where: str):
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table of parameters. Got {table!r} instead.")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k, v in table.items():
        if k not in fields:
            raise ConfigError(f"{where}: unknown key {k!r}. Expected one of {sorted(fields)}.")
        if fields[k].type == "str" and not isinstance(v, str):
            raise ConfigError(f"{where}: expected a string for {k!r}. Got {v!r} instead.")
    try:
        return cls(**table)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def _coerce_floats(obj) -> None:
    """Float fields hold finite floats (so 15 and 15.0 hash alike, and inf never reaches a key)."""
    for f in dataclasses.fields(obj):
        if f.type == "float":
            v = getattr(obj, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"Expected a finite number for {f.name}. Got {v!r} instead.")
            object.__setattr__(obj, f.name, float(v))


def _positive(obj, name: str, lo: float, hi: float) -> None:
    v = getattr(obj, name)
    if not (isinstance(v, (int, float)) and lo <= v <= hi):
        raise ConfigError(f"Expected {name} within {lo}-{hi}. Got {v!r} instead.")


def _canonical_levels(spec: str) -> str:
    lv = parse_levels(spec)
    return ",".join(lv)
