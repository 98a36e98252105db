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
from .errors import ConfigError, closest
from .motion import PROFILES
from .sim.cannula import CannulaSpec
from .sim.carm import CarmParams


@dataclass(frozen=True)
class ImportParams:
    """Stage ``import``.

    spacing_mm : isotropic output spacing (the study raises CT resolution so
        pedicles show in DRRs; 0.5 mm by default).
    levels : level range to keep (T1-L5 or part of it); the crop covers
        those present plus ``margin_mm``.
    context_mm : the crop reaches this much further head- and footwards
        (within the image), so that a view of the first or last kept level
        shows the anatomy that continues beyond it, as a C-arm does, not the
        volume's end (a view's field at the isocentre is ~104 mm, offsets
        move it up to 25 mm: 80 mm covers it). 0: the margin alone.
    box_mm : the crop is at least this wide left-right and front-back,
        centred on the kept vertebrae (within the image), so every level's
        rays cross the same depth of body however many levels are kept (a
        tight crop round 17 levels of a kyphotic column reaches 55 mm
        further forward than one round 3). 0: the margin alone.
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
    context_mm: float = 0.0
    box_mm: float = 0.0
    ct_smooth_sigma_mm: float = 0.5
    mask_smooth_sigma_mm: float = 0.5
    air_below_hu: float = -800.0
    bone_above_hu: float = 350.0
    mesh_smooth_sigma_vox: float = 0.5

    def __post_init__(self):
        _coerce_floats(self)
        _positive(self, "spacing_mm", 0.1, 5.0)
        _positive(self, "margin_mm", 0.0, 200.0)
        _positive(self, "context_mm", 0.0, 300.0)
        _positive(self, "box_mm", 0.0, 600.0)
        _positive(self, "ct_smooth_sigma_mm", 0.0, 5.0)
        _positive(self, "mask_smooth_sigma_mm", 0.0, 5.0)
        _positive(self, "mesh_smooth_sigma_vox", 0.0, 3.0)
        if not self.air_below_hu < self.bone_above_hu:
            raise ConfigError(
                f"Expected air_below_hu < bone_above_hu. Got {self.air_below_hu} and {self.bone_above_hu} instead."
            )
        object.__setattr__(self, "levels", _canonical_levels(self.levels))

    @property
    def level_list(self) -> tuple[str, ...]:
        return parse_levels(self.levels)

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        if not out["context_mm"]:
            del out["context_mm"]  # added later: stores built without it keep their keys
        if not out["box_mm"]:
            del out["box_mm"]
        return out


@dataclass(frozen=True)
class SsmParams:
    """Stage ``ssm`` (per level): the atlas and the shape model built from it.

    atlas : "phantom" (the default: phantom subjects whose pedicle axes are
        known by construction) or the path of an atlas CSV (columns subject,
        level, mesh, annotations; optional frame RAS|LPS for the mesh), paths
        relative to the CSV; annotations are 3D Slicer markups (.mrk.json).
    atlas_subjects, atlas_first_seed : the phantom atlas: seeds first..first+n-1
        (kept away from the seeds of dataset phantoms).
    template_spacing_mm : edge length of the decimated template (correspondence density).
    variance_kept : share of the shape variance the PCA modes keep.
    min_members : fewer usable atlas members than this fail the level.
    """

    atlas: str = "phantom"
    atlas_subjects: int = 8
    atlas_first_seed: int = 9001
    template_spacing_mm: float = 1.5
    variance_kept: float = 0.95
    min_members: int = 3

    def __post_init__(self):
        _coerce_floats(self)
        _positive(self, "atlas_subjects", 2, 200)
        _positive(self, "atlas_first_seed", 0, 2**31 - 1)
        _positive(self, "template_spacing_mm", 0.5, 5.0)
        _positive(self, "variance_kept", 0.5, 1.0)
        _positive(self, "min_members", 2, 200)
        if not self.atlas:
            raise ConfigError('Expected atlas = "phantom" or the path of an atlas CSV. Got an empty string instead.')

    @property
    def is_phantom(self) -> bool:
        return self.atlas == "phantom"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class PlanParams:
    """Stage ``plan`` (per vertebra): propagation, candidates and filtering.

    cannula_radius_mm : the graded cylinder's radius (2 mm diameter).
    min_mean_wall_mm : candidates with a lower mean wall distance are rejected.
    offset_mm, offset_step_mm : entry offsets across the axis (a disc).
    offset_max_mm : if no candidate within ``offset_mm`` passes, the disc
        widens by ``offset_mm`` at a time up to this radius.
    tilt_deg, tilt_step_deg : axis tilts about the entry (a cone).
    max_dock_mm : the cannula must be fully in the bone this close to the entry.
    max_entry_shift_mm : how far along the line the entry may move from the
        propagated one (more: the line leaves the bone on the way).
    step_mm : sampling step of the clearance profile.
    exact_checks : best-ranked candidates re-checked exactly before giving up.
    rank_cap_mm : when ranking candidates, clearance beyond this counts as
        this (0: off, the study's plain mean). See ``planning`` for why.
    max_fit_rmse_mm : an SSM fit worse than this rejects the vertebra.
    min_length_share : a trajectory shorter than this share of the level's
        atlas mean length is rejected (a fit gone wrong puts the target short).
    fit_regularisation, residual_sigma_mm : see geometry.ssm.fit_ssm.
    target_wall_mm : the target keeps this clearance from the far cortex: a propagated target
        closer to it (or past it) is drawn back along the axis to where the clearance is this
        (the phantoms' ground truth keeps 3 mm; 0: the propagated depth as it is).
    """

    cannula_radius_mm: float = 1.0
    min_mean_wall_mm: float = 1.0
    offset_mm: float = 1.0
    offset_step_mm: float = 0.5
    offset_max_mm: float = 3.0
    tilt_deg: float = 0.0
    tilt_step_deg: float = 1.0
    max_dock_mm: float = 6.0
    max_entry_shift_mm: float = 6.0
    step_mm: float = 0.5
    exact_checks: int = 5
    rank_cap_mm: float = 0.0
    max_fit_rmse_mm: float = 3.0
    min_length_share: float = 0.5
    fit_regularisation: float = 1.0
    residual_sigma_mm: float = 4.0
    target_wall_mm: float = 3.0

    def __post_init__(self):
        _coerce_floats(self)
        _positive(self, "cannula_radius_mm", 0.1, 5.0)
        _positive(self, "min_mean_wall_mm", 0.0, 10.0)
        _positive(self, "offset_mm", 0.0, 10.0)
        _positive(self, "offset_step_mm", 0.05, 5.0)
        _positive(self, "offset_max_mm", 0.0, 10.0)
        _positive(self, "tilt_deg", 0.0, 20.0)
        _positive(self, "tilt_step_deg", 0.1, 10.0)
        _positive(self, "max_dock_mm", 0.5, 30.0)
        _positive(self, "max_entry_shift_mm", 0.5, 30.0)
        _positive(self, "step_mm", 0.05, 2.0)
        _positive(self, "exact_checks", 1, 100)
        _positive(self, "rank_cap_mm", 0.0, 50.0)
        _positive(self, "max_fit_rmse_mm", 0.1, 20.0)
        _positive(self, "min_length_share", 0.0, 1.0)
        _positive(self, "fit_regularisation", 0.0, 1e6)
        _positive(self, "residual_sigma_mm", 0.0, 50.0)
        _positive(self, "target_wall_mm", 0.0, 10.0)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SimParams:
    """The X-ray simulator (``[sim]``), shared by episode synthesis and rollout.

    kvp, al_mm, anode_deg : tube voltage, added aluminium filtration and anode
        angle of the spekpy spectrum (REFERENCE: 90-120 kVp with Al).
    bin_kev : spectrum bin width (1 keV: within 0.02 % of 0.5 keV bins on the
        real CT, ``benchmarks/bench_drr.py``).
    step_mm : ray sampling step (1 mm at 0.5 mm voxels changes the images by
        < 0.1 % of their range against 0.5 mm, at half the cost).
    sdd_mm, sid_mm, detector_mm, image_px : C-arm geometry of the full views
        (``sim.carm``); crop_px, crop_margin_mm : the crops.
    max_rotation_deg, max_shift_mm : per-episode random view offsets (the
        study: +-5 deg, +-25 mm).
    cannula_diameter_mm, cannula_length_mm : the rendered steel cannula (11G,
        the study's 14 cm).
    photons : quantum noise, photons per pixel of the open beam (0: off).
    """

    kvp: float = 100.0
    al_mm: float = 3.0
    anode_deg: float = 12.0
    bin_kev: float = 1.0
    step_mm: float = 1.0
    sdd_mm: float = CarmParams.sdd_mm
    sid_mm: float = CarmParams.sid_mm
    detector_mm: float = CarmParams.detector_mm
    image_px: int = CarmParams.image_px
    crop_px: int = CarmParams.crop_px
    crop_margin_mm: float = CarmParams.crop_margin_mm
    max_rotation_deg: float = CarmParams.max_rotation_deg
    max_shift_mm: float = CarmParams.max_shift_mm
    cannula_diameter_mm: float = CannulaSpec.outer_diameter_mm
    cannula_length_mm: float = CannulaSpec.length_mm
    photons: float = 0.0

    _BOUNDS = {
        "kvp": (40.0, 150.0),
        "al_mm": (0.0, 20.0),
        "anode_deg": (5.0, 30.0),
        "bin_kev": (0.5, 10.0),
        "step_mm": (0.05, 5.0),
        "sdd_mm": (300.0, 2000.0),
        "sid_mm": (100.0, 2000.0),
        "detector_mm": (10.0, 500.0),
        "image_px": (8, 2048),
        "crop_px": (8, 2048),
        "crop_margin_mm": (0.0, 100.0),
        "max_rotation_deg": (0.0, 45.0),
        "max_shift_mm": (0.0, 200.0),
        "cannula_diameter_mm": (0.5, 10.0),
        "cannula_length_mm": (10.0, 500.0),
        "photons": (0.0, 1e9),
    }

    def __post_init__(self):
        _coerce_floats(self)
        for name, (lo, hi) in self._BOUNDS.items():
            _positive(self, name, lo, hi)
        if not self.sid_mm < self.sdd_mm:
            raise ConfigError(
                "Expected sid_mm < sdd_mm (the isocentre between source and detector). "
                f"Got {self.sid_mm} and {self.sdd_mm} instead."
            )

    @property
    def carm(self) -> CarmParams:
        return CarmParams(**{f.name: getattr(self, f.name) for f in dataclasses.fields(CarmParams)})

    @property
    def cannula(self) -> CannulaSpec:
        return CannulaSpec(self.cannula_diameter_mm, self.cannula_length_mm)

    def spectrum(self):
        from .sim.physics import tube_spectrum

        return tube_spectrum(self.kvp, self.al_mm, self.anode_deg, self.bin_kev)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


VIEW_NAMES: tuple[str, ...] = ("ap", "lat", "ap-crop", "lat-crop")


def canonical_views(views, what: str = "views") -> tuple[str, ...]:
    """Known views, each once, in canonical order (ConfigError otherwise)."""
    given = list(views) if isinstance(views, (list, tuple)) else [views]
    if not given or any(v not in VIEW_NAMES for v in given) or len(set(given)) != len(given):
        raise ConfigError(f"Expected {what} from {list(VIEW_NAMES)}, each once. Got {given} instead.")
    return tuple(v for v in VIEW_NAMES if v in given)


@dataclass(frozen=True)
class EpisodeParams:
    """Stage ``episodes`` (per accepted trajectory x repeat), see ``xspine_data.motion``.

    repeats : episodes per accepted trajectory (each its own views and start).
    steps : T, poses (and images) per episode (the study: 200).
    min_phase_steps, mm_per_rad : the step budget (a phase gets at least
        this many moves; a pivot of 1 rad weighs like this many mm of path).
    init : "random" (a start near the entry) or "center" (the study's
        ablation: a fixed start ``center_distance_mm`` behind the vertebra's
        centre along the AP beam).
    init_distance_min_mm, init_distance_max_mm : random start's tip distance
        from the entry; init_angle_min_deg, init_angle_max_deg : its shaft's
        angle off the planned axis; init_cone_deg : how far off the approach
        line (back along the axis) the start may lie.
    views : the rendered views, a subset of ap, lat, ap-crop, lat-crop (kept
        in that order; all four by default, as DESIGN's images (T, 4, H, W)).
    profile : progress within a phase, "min-jerk" (from rest to rest, the default) or
        "constant" (every move of a phase the same size: a label one frame can tell).
    """

    repeats: int = 1
    steps: int = 200
    min_phase_steps: int = 10
    mm_per_rad: float = 50.0
    init: str = "random"
    init_distance_min_mm: float = 20.0
    init_distance_max_mm: float = 60.0
    init_angle_min_deg: float = 5.0
    init_angle_max_deg: float = 25.0
    init_cone_deg: float = 45.0
    center_distance_mm: float = 60.0
    views: tuple = VIEW_NAMES
    profile: str = "min-jerk"

    def __post_init__(self):
        _coerce_floats(self)
        _positive(self, "repeats", 1, 1000)
        _positive(self, "steps", 4, 10000)
        _positive(self, "min_phase_steps", 1, 1000)
        _positive(self, "mm_per_rad", 0.0, 1000.0)
        for name in ("init_distance_min_mm", "init_distance_max_mm", "center_distance_mm"):
            _positive(self, name, 0.0, 500.0)
        for name in ("init_angle_min_deg", "init_angle_max_deg", "init_cone_deg"):
            _positive(self, name, 0.0, 90.0)
        if self.init not in ("random", "center"):
            raise ConfigError(f'Expected init = "random" or "center". Got {self.init!r} instead.')
        if self.steps < 3 * self.min_phase_steps + 1:
            raise ConfigError(
                f"Expected steps >= 3 x min_phase_steps + 1 = {3 * self.min_phase_steps + 1} "
                f"(three phases, then the stop). Got steps = {self.steps} instead."
            )
        if self.init_distance_min_mm > self.init_distance_max_mm or self.init_angle_min_deg > self.init_angle_max_deg:
            raise ConfigError("Expected each init_*_min no larger than its init_*_max.")
        object.__setattr__(self, "views", canonical_views(self.views))
        if self.profile not in PROFILES:
            raise ConfigError(f"Expected [episodes] profile in {list(PROFILES)}. Got {self.profile!r} instead.")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["views"] = list(self.views)
        if d["profile"] == "min-jerk":
            del d["profile"]  # added later: stores built without it keep their keys
        return d


@dataclass(frozen=True)
class SplitParams:
    """Stage ``splits``: train/val/test shares and the salt of the hash that assigns them.

    by : "subject" (the default: a subject's episodes share one split, which
        never changes when subjects are added) or "episode" (the study's
        random split over episodes, which lets one patient be in train and test).
    hold_out : manifest tags whose subjects are always test, whatever their draw (all their
        episodes too): a real CT among phantoms, say, is never trained on or chosen by. By
        default ``held-out``: a subject tagged so is test in every pipeline (the real example
        CTs' manifests and the fresh test cohort, ``manifests/test-cohort.csv``, carry it).
    """

    train: float = 0.7
    val: float = 0.2
    test: float = 0.1
    salt: str = "xspine"
    by: str = "subject"
    hold_out: tuple = ("held-out",)

    def __post_init__(self):
        ok = isinstance(self.hold_out, (list, tuple)) and all(isinstance(t, str) and t.strip() for t in self.hold_out)
        if not ok:
            raise ConfigError(f"Expected [splits] hold_out as a list of tags. Got {self.hold_out!r} instead.")
        object.__setattr__(self, "hold_out", tuple(t.strip() for t in self.hold_out))
        _coerce_floats(self)
        for name in ("train", "val", "test"):
            _positive(self, name, 0.0, 1.0)
        if abs(self.train + self.val + self.test - 1.0) > 1e-9:
            raise ConfigError(f"Expected train + val + test = 1. Got {self.train + self.val + self.test:g} instead.")
        if self.by not in ("subject", "episode"):
            raise ConfigError(f'Expected by = "subject" or "episode". Got {self.by!r} instead.')

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class EpisodeStageParams:
    """What the ``episodes`` stage's keys hash: its own table and the simulator's."""

    episodes: EpisodeParams
    sim: SimParams

    def __post_init__(self):
        crops = [v.endswith("-crop") for v in self.episodes.views]
        if self.sim.image_px != self.sim.crop_px and any(crops) and not all(crops):
            raise ConfigError(
                "Expected [sim] image_px = crop_px for episodes (images are one (T, V, H, W) array). "
                f"Got {self.sim.image_px} and {self.sim.crop_px} instead."
            )

    def to_dict(self) -> dict:
        return {"episodes": self.episodes.to_dict(), "sim": self.sim.to_dict()}


@dataclass(frozen=True)
class Pipeline:
    """A whole recipe. ``source`` says where it was read from (not hashed)."""

    name: str = "default"
    description: str = ""
    import_: ImportParams = field(default_factory=ImportParams)
    ssm: SsmParams = field(default_factory=SsmParams)
    plan: PlanParams = field(default_factory=PlanParams)
    sim: SimParams = field(default_factory=SimParams)
    episodes: EpisodeParams = field(default_factory=EpisodeParams)
    splits: SplitParams = field(default_factory=SplitParams)
    source: str = "<defaults>"

    def __post_init__(self):
        EpisodeStageParams(self.episodes, self.sim)  # cross-table checks, before any work

    @property
    def episode_stage(self) -> EpisodeStageParams:
        return EpisodeStageParams(self.episodes, self.sim)


#: pipeline tables: the stages' parameters, and ``sim`` (used by episodes and rollout)
_STAGES = {
    "import": ("import_", ImportParams),
    "ssm": ("ssm", SsmParams),
    "plan": ("plan", PlanParams),
    "sim": ("sim", SimParams),
    "episodes": ("episodes", EpisodeParams),
    "splits": ("splits", SplitParams),
}


#: the pipelines packaged with xspine_data, by name (``--pipeline NAME``)
PACKAGED_PIPELINES = ("default", "demo")


def load_pipeline(path: str | Path | None = None) -> Pipeline:
    """Read a pipeline TOML: a path, or a packaged recipe by name (``None`` or ``"default"``: the default,
    study quality; ``"demo"``: the embedded demo's fast one)."""
    if path is None or str(path) in PACKAGED_PIPELINES:
        name = "default" if path is None else str(path)
        text = resources.files("xspine_data").joinpath(f"recipes/{name}.toml").read_text()
        return parse_pipeline(text, name)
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
            raise ConfigError(f"{source}: unknown pipeline key {key!r}. Expected one of {known}.{closest(key, known)}")
    ssm = kwargs.get("ssm")
    try:
        Pipeline(**{**kwargs, "ssm": ssm or SsmParams()})
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
    if ssm is not None and not ssm.is_phantom and not Path(ssm.atlas).expanduser().is_absolute():
        base = Path(source).parent if source not in ("default", "<defaults>") else Path.cwd()
        kwargs["ssm"] = dataclasses.replace(ssm, atlas=str((base / Path(ssm.atlas).expanduser()).resolve()))
    return Pipeline(**kwargs)


def _build(cls, table, where: str):
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table of parameters. Got {table!r} instead.")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k, v in table.items():
        if k not in fields:
            raise ConfigError(f"{where}: unknown key {k!r}. Expected one of {sorted(fields)}.{closest(k, fields)}")
        if fields[k].type == "str" and not isinstance(v, str):
            raise ConfigError(f"{where}: expected a string for {k!r}. Got {v!r} instead.")
    try:
        return cls(**table)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def _coerce_floats(obj) -> None:
    """Float fields hold finite floats (so 15 and 15.0 hash alike, and inf never reaches a key);
    int fields hold ints."""
    for f in dataclasses.fields(obj):
        if f.type == "float":
            v = getattr(obj, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"Expected a finite number for {f.name}. Got {v!r} instead.")
            object.__setattr__(obj, f.name, float(v))
        elif f.type == "int":
            v = getattr(obj, f.name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"Expected a whole number for {f.name}. Got {v!r} instead.")


def _positive(obj, name: str, lo: float, hi: float) -> None:
    v = getattr(obj, name)
    if not (isinstance(v, (int, float)) and lo <= v <= hi):
        raise ConfigError(f"Expected {name} within {lo}-{hi}. Got {v!r} instead.")


def _canonical_levels(spec: str) -> str:
    lv = parse_levels(spec)
    return ",".join(lv)
