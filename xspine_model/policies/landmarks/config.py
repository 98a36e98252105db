"""The landmark policy's ``[model]`` table (``Config``) and the statistics it takes from the train
episodes (``Stats``, ``train_stats``): the detector's input scale and the controller's step bounds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from xspine_data.anatomy.levels import PROCEDURE_LEVELS, procedure_index
from xspine_data.config import VIEW_NAMES, canonical_views
from xspine_data.dataset import LANDMARKS, Episodes
from xspine_data.errors import ConfigError, InputError
from xspine_data.motion import ACTION_DIM, INSERTION, NAVIGATION, ORIENTATION

K = len(LANDMARKS)  # tip, shaft, entry, target
REMOVED = ("level_prior", "level_film")  # switches removed on 2026-12-24, always on since
TIP, SHAFT, ENTRY, TARGET = range(K)
LEVELS = PROCEDURE_LEVELS  # the treated levels a detector can be conditioned on, T1-L5


def level_name(level: str) -> str:
    """The procedure level ``level`` is treated as (a transitional T13 as T12, L6 as L5), refused
    outside T1-L5."""
    return LEVELS[procedure_index(level)]


def level_index(level: str | None) -> int:
    """The detector's index of the treated level ``level``; a level-conditioned detector needs it
    (a procedure knows which vertebra it treats, as it knows the side)."""
    if level is None:
        raise ConfigError(
            "the landmark detector is conditioned on the treated level; "
            "the observation names none (give the level, e.g. --level T12)"
        )
    return procedure_index(level)


@dataclass(frozen=True)
class Config:
    """The ``[model]`` table of ``kind = "landmarks"``.

    views : input views; at least one AP (ap, ap-crop) and one LAT (lat,
        lat-crop), else nothing can be triangulated.
    width : channels of the detector's first level (doubling per level).
    stride : heatmap stride, 2 or 4 (128 px images give 32 x 32 heatmaps at 4).
    shaft_mm : how far behind the tip the shaft landmark sits.
    sigma : the heatmap target's Gaussian sigma, in heatmap cells.
    ce_weight, vis_weight : weights of the heatmap cross-entropy and the
        visibility loss beside the coordinate L1 (in heatmap cells).
    vis_threshold : a landmark is used in a view above this probability.
    gain : proportional gain of the control law (share of the remaining
        error taken per step, within the step bounds).
    tol_mm, tol_deg : when the tip is at the entry and the shaft on the axis.
    conf_mm : residual (mm) at which a step is halved.
    filter : weight of the commanded prediction in the tip and shaft estimate.
    min_baseline_deg : a landmark needs views at least this far apart.
    reject_px : a view whose reprojection error exceeds this is dropped (while two views that
        far apart remain) and the landmark triangulated again.
    anatomy_from_crops : place the entry and target from the crops alone when the policy has
        an AP and a LAT crop, whose pixels are finer. Measured on the val split (v2 phantoms,
        landmarks-short, 200 frames, ``benchmarks/bench_anatomy_views.py``): median single-frame
        3-D errors of 1.13 (entry) and 1.25 mm (target) from the crops against 1.04 and 1.25 mm
        from all views (means 1.26 / 1.72 against 1.20 / 1.78): level within the noise, so the
        default stays (it was first chosen on test-split figures, which are no longer used).
    probe_mm : while no view sees the tip, the policy advances along its own shaft (a start
        points into the patient), by half a navigation step at a time, up to this far.
    prior_widen : the level check. Every view frames its level alike (a crop round the treated
        vertebra, a full view round the C-arm's isocentre), so the train frames put the entry and
        target in a narrow band of each view (``Stats.prior``: in a crop the sd is 3-9 px of 128,
        while a neighbouring level's pedicle lies ~40 px away). The detector's heatmap logits of
        those two landmarks get the log of that Gaussian, its sd widened this many times, before
        the read-out: of two look-alike pedicles the one at this level wins. 0 turns it off; runs
        whose statistics have no prior (trained before it existed, see ``xspine-model restat``)
        read out as before. One prior per side, since the AP views tell the pedicles apart. The
        widening was chosen on the val split (``docs/results.md``).
    highpass_px : display normalisation of each view, as a C-arm display's unsharp mask: the view's
        line integrals less their Gaussian blur of this sd (pixels), in training and in rollouts
        alike (``Stats.normalise_images``). A large smooth density over the column (the heart,
        the aorta, contrast) becomes a near-constant offset, which it takes away. 0: off (the
        recipe). A candidate of the thoracic issue, measured on val (docs/results.md).
    highpass_channel_px : the same high-pass (the standardised view less its Gaussian blur of this
        sd, pixels) given to the detector as a second input channel beside the view itself
        (``Detector``), so that it may read the fine detail where a smooth density covers it and
        the whole view elsewhere. 0: off (the recipe: one channel).
    check_shots : ask for a bi-plane shot only where the policy needs one (``LandmarkPolicy.wants_shot``),
        and move open-loop in between on its own commands: at its start, while it does not see the
        tip, where its estimate says a phase has ended (each phase is left only on a measured tip or
        shaft), and where the tip's predicted error since the last shot, ``motion_error`` times the
        distance commanded, exceeds ``check_mm``. A rollout setting (false: a shot at every step).
    check_mm, motion_error : that bound (mm) and the robot's relative error per mm of commanded
        tip motion (the simulator's motion is exact: the bound is what a real robot would need).
    check_unfixed_mm : with check shots, how far (mm of commanded tip motion) the policy moves between
        shots while the last one did not fix the tip in 3-D: while it probes for an unseen tip, and
        while it drives a tip that one direction's views place on a ray only (at the other fields'
        edge), whose error the motion bound does not cover. A probe with a shot every step spent a
        budget of 5 in 5 steps of 0.9 mm on the val split.
    The treated level, which a procedure knows as it knows the side, is an input (the recipe, chosen
    on val; its switches ``level_prior`` and ``level_film`` were removed on 2026-12-24, see
    docs/policies.md, "Removed variants"). It picks the prior: the train frames of that level
    alone (``Stats.level_prior``; a landmark seen in a view fewer than ``LEVEL_PRIOR_MIN`` times there
    keeps the pooled one), since the pooled prior's mean is the levels' average, which at T12, the
    one level whose pedicles diverge, lies towards the midline of where the target is. And it
    conditions the detector: a FiLM scale and shift per (view, level), added to the (view, side)
    one at the bottleneck and before the heatmap head, starting at zero (a level never trained
    reads as the pooled detector). The entry and target are the plan's, and a plan follows its
    level's pedicle angles; without the level the detector learns the levels' average pattern."""

    kind: str = "landmarks"
    views: tuple = VIEW_NAMES
    width: int = 16
    stride: int = 4
    shaft_mm: float = 30.0
    sigma: float = 1.0
    ce_weight: float = 0.1
    vis_weight: float = 0.1
    vis_threshold: float = 0.5
    gain: float = 0.5
    tol_mm: float = 0.5
    tol_deg: float = 0.5
    conf_mm: float = 1.0
    filter: float = 0.5
    min_baseline_deg: float = 20.0
    reject_px: float = 3.0
    anatomy_from_crops: bool = True
    probe_mm: float = 40.0
    prior_widen: float = 3.0
    highpass_px: float = 0.0
    highpass_channel_px: float = 0.0
    check_shots: bool = False
    check_mm: float = 1.0
    motion_error: float = 0.02
    check_unfixed_mm: float = 10.0
    action_dim: int = ACTION_DIM

    @classmethod
    def migrate(cls, table: dict, source: str = "") -> dict:
        """A ``[model]`` table, or a run's recorded one, without the switches removed on 2026-12-24
        (``REMOVED``) where they hold the value kept, so runs made before load as they were
        trained; the other value is refused in one line."""
        table = dict(table)
        for k in REMOVED:
            if k in table and table.pop(k) is not True:
                where = f"{source}: " if source else ""
                raise ConfigError(
                    f"{where}[model] {k} = false is a variant removed on 2026-12-24: the landmark policy always "
                    f'has {k} = true (docs/policies.md, "Removed variants"). Drop the key (a run trained '
                    "with it needs xspine before that date)."
                )
        return table

    def __post_init__(self):
        if self.kind != "landmarks":
            raise ConfigError(f'Expected kind = "landmarks". Got {self.kind!r} instead.')
        object.__setattr__(self, "views", canonical_views(self.views, "model views"))
        if not ({"ap", "ap-crop"} & set(self.views) and {"lat", "lat-crop"} & set(self.views)):
            raise ConfigError(
                "Expected an AP and a LAT view among the landmark policy's views (it triangulates). "
                f"Got {list(self.views)} instead."
            )
        if isinstance(self.width, bool) or not isinstance(self.width, int) or self.width < 4:
            raise ConfigError(f"Expected a whole number >= 4 for model width. Got {self.width!r} instead.")
        if self.stride not in (2, 4):
            raise ConfigError(f"Expected model stride 2 or 4. Got {self.stride!r} instead.")
        for name in ("shaft_mm", "sigma", "tol_mm", "tol_deg", "conf_mm", "min_baseline_deg", "reject_px", "probe_mm",
                     "check_mm", "check_unfixed_mm"):  # fmt: skip
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(f"Expected a positive number for model {name}. Got {v!r} instead.")
            object.__setattr__(self, name, float(v))
        for name in ("ce_weight", "vis_weight", "prior_widen", "highpass_px", "highpass_channel_px", "motion_error"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise ConfigError(f"Expected a non-negative number for model {name}. Got {v!r} instead.")
            object.__setattr__(self, name, float(v))
        for name in ("vis_threshold", "gain", "filter"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not 0.0 <= v <= 1.0
                or (name == "gain" and v == 0)
            ):
                raise ConfigError(
                    f"Expected model {name} in {'(0, 1]' if name == 'gain' else '[0, 1]'}. Got {v!r} instead."
                )
            object.__setattr__(self, name, float(v))
        for name in ("anatomy_from_crops", "check_shots"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"Expected true or false for model {name}. Got {getattr(self, name)!r} instead.")
        if self.action_dim != ACTION_DIM:
            raise ConfigError(f"Expected action_dim = {ACTION_DIM}. Got {self.action_dim} instead.")


@dataclass(frozen=True)
class Stats:
    """image_mean, image_std : of -ln(I/I0) over train frames (the detector's input scale);
    step_mm, step_rad, insert_mm : the largest translation (navigation), rotation
    (orientation) and insertion step of the train episodes;
    phase_steps : the longest navigation, orientation and insertion of them (moves);
    prior : where train frames put the entry and target in each view, per side, {"left" |
        "right": {view: {landmark: [mean u, mean v, sd u, sd v]}}} in pixels (the level check,
        ``Config.prior_widen``); None for runs trained before it existed;
    level_prior : the same per treated level, {level: {side: {view: ...}}}, from that level's train
        frames; None for runs trained before it existed (they read out with the pooled one);
    highpass_px : the model's ``highpass_px``, applied before the mean and sd (0: none; runs
        trained before it existed read back 0)."""

    image_mean: float
    image_std: float
    step_mm: float
    step_rad: float
    insert_mm: float
    phase_steps: tuple
    prior: dict | None = None
    level_prior: dict | None = None
    highpass_px: float = 0.0

    def to_dict(self) -> dict:
        d = {**self.__dict__, "phase_steps": list(self.phase_steps)}
        for key in ("prior", "level_prior"):
            if d[key] is None:
                del d[key]  # added later: older statistics read back unchanged
        if not d["highpass_px"]:
            del d["highpass_px"]
        return d

    def prior_of(self, side: int, level: str | None) -> dict | None:
        """The prior ({view: {landmark: [...]}}) of ``side`` (0 left, 1 right): the treated
        ``level``'s where the statistics have it, the pooled one for the rest (and for no level)."""
        pooled = (self.prior or {}).get(SIDES[int(side)])
        if not (self.level_prior and level is not None):
            return pooled
        mine = self.level_prior.get(level_name(level), {}).get(SIDES[int(side)], {})
        views = set(pooled or {}) | set(mine)
        return {v: {**(pooled or {}).get(v, {}), **mine.get(v, {})} for v in sorted(views)} or None

    @classmethod
    def from_dict(cls, d: dict) -> Stats:
        return cls(
            float(d["image_mean"]),
            float(d["image_std"]),
            float(d["step_mm"]),
            float(d["step_rad"]),
            float(d["insert_mm"]),
            tuple(int(x) for x in d["phase_steps"]),
            d.get("prior"),
            d.get("level_prior"),
            float(d.get("highpass_px", 0.0)),
        )

    def normalise_images(self, x: np.ndarray) -> np.ndarray:
        """(..., H, W) -ln(I/I0) -> the detector's input: high-passed (``highpass_px``), then
        standardised."""
        return ((highpass(x, self.highpass_px) - self.image_mean) / self.image_std).astype(np.float32)


def highpass(x: np.ndarray, sigma_px: float) -> np.ndarray:
    """Each image (the last two axes) less its Gaussian blur of ``sigma_px`` (unchanged at 0)."""
    if sigma_px <= 0:
        return x
    x = np.asarray(x, np.float32)
    return x - ndimage.gaussian_filter(x, [0.0] * (x.ndim - 2) + [sigma_px, sigma_px], mode="nearest")


def train_stats(eps: Episodes, cfg, frames: int = 64, prior_frames: int = 256, level_frames: int = 96) -> Stats:
    """Image statistics, per-phase step bounds and the landmark prior of the train episodes, pooled
    and each level's (from ``level_frames`` frames of it)."""
    if not len(eps):
        raise InputError(
            "the train split has no episodes (build episodes and splits first, or change [splits])",
            file=eps.store.table_path("episodes"),
        )
    step_mm = step_rad = insert_mm = 0.0
    longest = np.zeros(3, int)
    for i in eps.ids:
        ep = eps.open(i)
        a, ph = ep.actions, ep.phase
        step_mm = max(step_mm, float(np.linalg.norm(a[ph == NAVIGATION, 0:3], axis=1).max(initial=0.0)))
        step_rad = max(step_rad, float(np.linalg.norm(a[ph == ORIENTATION, 3:6], axis=1).max(initial=0.0)))
        insert_mm = max(insert_mm, float(a[ph == INSERTION, 6].max(initial=0.0)))
        r = eps.rows[i]
        longest = np.maximum(longest, [r["n_navigation"], r["n_orientation"], r["n_insertion"]])
    rng = np.random.default_rng(cfg.train.seed)
    px = []
    for _ in range(frames):
        ep = eps.open(eps.ids[int(rng.integers(len(eps)))])
        sel = [ep.views.index(v) for v in cfg.model.views]
        px.append(highpass(ep.images_at(int(rng.integers(ep.steps)))[sel], cfg.model.highpass_px).ravel()[::7])
    px = np.concatenate(px)
    return Stats(
        float(px.mean()),
        float(max(px.std(), 1e-3)),
        step_mm,
        step_rad,
        insert_mm,
        tuple(int(n) for n in longest),
        landmark_prior(eps, eps.ids, cfg.model.views, cfg.model.shaft_mm, prior_frames, cfg.train.seed),
        level_priors(eps, cfg.model.views, cfg.model.shaft_mm, level_frames, cfg.train.seed),
        cfg.model.highpass_px,
    )


SIDES = ("left", "right")  # the action's side flag: 0, 1


LEVEL_PRIOR_MIN = 8  # sightings a level's prior needs of a landmark in a view (else the pooled one is used)


def landmark_prior(eps: Episodes, ids, views, shaft_mm: float, frames: int, seed: int, least: int = 2) -> dict:
    """{side: {view: {"entry" | "target": [mean u, mean v, sd u, sd v]}}} (pixels, sd at least 1)
    of the entry and target where they are visible (in at least ``least`` frames), over ``frames``
    seeded random frames of the episodes ``ids`` of ``eps`` (``Stats.prior``)."""
    rng = np.random.default_rng([seed, 1])
    seen: dict = {}
    for _ in range(frames if len(ids) else 0):
        ep = eps.open(ids[int(rng.integers(len(ids)))])
        side = SIDES[int(ep.actions[0, 10])]
        uv, vis = ep.landmarks(int(rng.integers(ep.steps)), shaft_mm)
        for v in views:
            i = ep.views.index(v)
            for k in (ENTRY, TARGET):
                if vis[i, k]:
                    seen.setdefault((side, v, k), []).append(uv[i, k])
    out: dict = {}
    for (side, v, k), pts in sorted(seen.items()):
        if len(pts) >= least:
            a = np.asarray(pts, float)
            mean, sd = a.mean(0).tolist(), np.maximum(a.std(0), 1.0).tolist()
            out.setdefault(side, {}).setdefault(v, {})[LANDMARKS[k]] = [*mean, *sd]
    return out


def level_priors(eps: Episodes, views, shaft_mm: float, frames: int, seed: int) -> dict:
    """{level: ``landmark_prior``} of each treated level's train episodes (``Stats.level_prior``),
    a transitional vertebra counted as the level it is planned as; a landmark seen fewer than
    ``LEVEL_PRIOR_MIN`` times at a level is left out (its pooled prior stands in)."""
    by_level: dict[str, list] = {}
    for i in eps.ids:
        by_level.setdefault(level_name(eps.rows[i]["level"]), []).append(i)
    out = {}
    for lv in LEVELS:
        prior = landmark_prior(eps, by_level.get(lv, []), views, shaft_mm, frames, seed, LEVEL_PRIOR_MIN)
        if prior:
            out[lv] = prior
    return out
