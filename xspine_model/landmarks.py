"""The landmark policy (``kind = "landmarks"``): read the bi-plane images as a surgeon does.

At every step it

1. **detects** four landmarks in every view (``Detector``): the cannula tip,
   a point on the shaft ``shaft_mm`` behind it, and the planned entry and
   target of the requested side, each a heatmap read out by soft-argmax
   (sub-pixel), with a visibility probability;
2. **triangulates** each landmark from the views that see it
   (``xspine_data.geometry.triangulate``: DLT, then least squares on the
   reprojection error), through the views' 3x4 projection matrices; the
   residual in mm is its confidence;
3. **controls** the cannula with the expert's phase logic (``Controller``):
   move the tip to the entry (orientation fixed), pivot about the tip onto
   the entry -> target axis, advance along the shaft to the estimated target
   depth, then stop. Steps are bounded by the largest the train episodes
   take in each phase and shrink with the residuals (a doubtful estimate
   makes a small step, never a jump).

Inputs are what a calibrated bi-plane C-arm gives (``policy.Observation``):
images, projection matrices, side. Never the plan, never the true pose.

Two choices a reader should know:

- The anatomy does not move during a procedure (the C-arm is fixed, as in
  the study), so the entry and target estimates of all steps so far are
  averaged, weighted by 1 / (residual^2 + 0.5^2 mm^2). The tip and shaft
  move; their estimate blends the new triangulation with the prediction
  from the policy's own last command (a complementary filter, weight
  ``filter`` on the prediction), as a robot knows what it commanded.
- The actions are in the cannula's frame, whose roll about the shaft a
  cylinder does not show. The policy assumes the robot's convention at the
  start, the frame's x axis towards the patient's right (the LAT beam's
  direction, which the LAT projection matrix gives, within the C-arm's few
  degrees of offset), then carries that frame along with its own rotation
  commands. A roll error only turns the translation a little about the
  shaft; the closed loop corrects it.

Labels come from the store without any new simulation:
``xspine_data.dataset.Episode.landmarks`` projects the stored poses and plan
through the stored projection matrices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import nn
from torch.nn import functional as F

from xspine_data.config import VIEW_NAMES, canonical_views
from xspine_data.dataset import LANDMARKS, Episodes
from xspine_data.errors import ConfigError, InputError
from xspine_data.geometry.triangulate import DegenerateViews, baseline_deg, camera_centres, triangulate
from xspine_data.motion import ACTION_DIM, INSERTION, NAVIGATION, ORIENTATION

from .augment import move_labels
from .data import ChunkDataset

K = len(LANDMARKS)  # tip, shaft, entry, target
TIP, SHAFT, ENTRY, TARGET = range(K)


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
        an AP and a LAT crop: their pixels are finer (on the cohort's test subjects, single-frame
        3-D errors of 0.98 and 2.45 mm from the crops against 1.34 and 3.09 mm from all views).
    probe_mm : while no view sees the tip, the policy advances along its own shaft (a start
        points into the patient), by half a navigation step at a time, up to this far."""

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
    action_dim: int = ACTION_DIM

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
        for name in ("shaft_mm", "sigma", "tol_mm", "tol_deg", "conf_mm", "min_baseline_deg", "reject_px", "probe_mm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(f"Expected a positive number for model {name}. Got {v!r} instead.")
            object.__setattr__(self, name, float(v))
        for name in ("ce_weight", "vis_weight"):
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
        if not isinstance(self.anatomy_from_crops, bool):
            raise ConfigError(
                f"Expected true or false for model anatomy_from_crops. Got {self.anatomy_from_crops!r} instead."
            )
        if self.action_dim != ACTION_DIM:
            raise ConfigError(f"Expected action_dim = {ACTION_DIM}. Got {self.action_dim} instead.")


@dataclass(frozen=True)
class Stats:
    """image_mean, image_std : of -ln(I/I0) over train frames (the detector's input scale);
    step_mm, step_rad, insert_mm : the largest translation (navigation), rotation
    (orientation) and insertion step of the train episodes;
    phase_steps : the longest navigation, orientation and insertion of them (moves)."""

    image_mean: float
    image_std: float
    step_mm: float
    step_rad: float
    insert_mm: float
    phase_steps: tuple

    def to_dict(self) -> dict:
        return {**self.__dict__, "phase_steps": list(self.phase_steps)}

    @classmethod
    def from_dict(cls, d: dict) -> Stats:
        return cls(
            float(d["image_mean"]),
            float(d["image_std"]),
            float(d["step_mm"]),
            float(d["step_rad"]),
            float(d["insert_mm"]),
            tuple(int(x) for x in d["phase_steps"]),
        )

    def normalise_images(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.image_mean) / self.image_std).astype(np.float32)


def train_stats(eps: Episodes, cfg, frames: int = 64) -> Stats:
    """Image statistics and per-phase step bounds of the train episodes."""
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
        px.append(ep.images_at(int(rng.integers(ep.steps)))[sel].ravel()[::7])
    px = np.concatenate(px)
    return Stats(
        float(px.mean()), float(max(px.std(), 1e-3)), step_mm, step_rad, insert_mm, tuple(int(n) for n in longest)
    )


class LandmarkDataset(ChunkDataset):
    """Random (episode, t) frames: normalised images of the model's views, the side,
    and each view's landmark pixels (V, K, 2) with their visibility (V, K)."""

    def __init__(
        self, store_root, split, cfg, stats: Stats, samples: int, seed: int, ids, augment=None, corrections=None
    ):
        super().__init__(store_root, split, cfg.model.views, 1, stats, samples, seed, ids, augment, corrections)
        self.shaft_mm = cfg.model.shaft_mm

    def item(self, eid: str, t: int) -> dict:
        ep = self.open(eid)
        uv, vis = ep.landmarks(t, self.shaft_mm)
        obs = self.observation(ep, t)
        size = tuple(obs["images"].shape[-2:])
        uv, vis = move_labels(uv[self.view_index], vis[self.view_index], obs.pop("shifts"), size)
        return {**obs, "uv": torch.from_numpy(uv.astype(np.float32)), "visible": torch.from_numpy(vis)}


def dataset(store_root, split, cfg, stats: Stats, samples, seed, ids, training: bool = False) -> LandmarkDataset:
    """Frames and their landmark labels (the kind interface: as ``act.dataset``); ``training``: the
    training set, with the run config's ``[augment]`` and ``[train] corrections``."""
    return LandmarkDataset(
        store_root,
        split,
        cfg,
        stats,
        samples,
        seed,
        ids,
        cfg.augment if training else None,
        cfg.train.corrections if training else None,
    )


# -- the detector ---------------------------------------------------------------------------------


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    def norm(c):
        return nn.GroupNorm(min(8, c // 4), c)

    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
        norm(cout),
        nn.ReLU(inplace=True),
        nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
        norm(cout),
        nn.ReLU(inplace=True),
    )


class Detector(nn.Module):
    """A small U-Net shared by the views: four stride-2 levels down (w, 2w, 4w, 8w
    channels), back up to ``stride`` with skip connections, one heatmap per landmark.
    The view and the side condition it by FiLM (a per-channel scale and shift) at the
    bottleneck and again before the heatmap head; a global-context vector (the
    bottleneck's mean) is added at the bottleneck so every cell knows the whole view."""

    def __init__(self, cfg: Config):
        super().__init__()
        w, self.stride = cfg.width, cfg.stride
        self.down = nn.ModuleList(
            [_block(1, w, 2), _block(w, 2 * w, 2), _block(2 * w, 4 * w, 2), _block(4 * w, 8 * w, 2)]
        )
        self.context = nn.Linear(8 * w, 8 * w)
        self.film_low = nn.Embedding(len(cfg.views) * 2, 2 * 8 * w)  # (view, side) -> scale, shift
        self.up3 = _block(8 * w + 4 * w, 4 * w, 1)  # stride 8
        self.up2 = _block(4 * w + 2 * w, 2 * w, 1)  # stride 4
        self.up1 = _block(2 * w + w, w, 1) if cfg.stride == 2 else None
        out = w if cfg.stride == 2 else 2 * w
        self.film_high = nn.Embedding(len(cfg.views) * 2, 2 * out)
        self.heat = nn.Conv2d(out, K, 1)
        self.vis = nn.Linear(8 * w, K)
        for emb in (self.film_low, self.film_high):  # start as the identity (scale 1, shift 0)
            nn.init.zeros_(emb.weight)

    @staticmethod
    def _film(x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        scale, shift = emb.chunk(2, dim=-1)
        return x * (1 + scale[..., None, None]) + shift[..., None, None]

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (N, 1, H, W) normalised; cond (N,) long = view index x 2 + side.
        Returns heatmap logits (N, K, H / stride, W / stride) and visibility logits (N, K)."""
        skips = []
        for level in self.down:
            x = level(x)
            skips.append(x)
        x = x + self.context(x.mean(dim=(2, 3)))[..., None, None]  # (N, 8w, H/16, W/16)
        x = self._film(x, self.film_low(cond))
        vis = self.vis(x.mean(dim=(2, 3)))
        for block, skip in ((self.up3, skips[2]), (self.up2, skips[1]), (self.up1, skips[0])):
            if block is None:
                break
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        x = self._film(x, self.film_high(cond))
        return self.heat(x), vis


def soft_argmax(logits: torch.Tensor, stride: int) -> torch.Tensor:
    """(..., h, w) heatmap logits -> (..., 2) expected pixel (u, v) of the softmax (DSNT's readout).

    Cell (i, j) covers image pixels [j s, (j + 1) s) of a stride-s map, so its
    centre is pixel j s + (s - 1) / 2 (pixel centres at integers)."""
    h, w = logits.shape[-2:]
    p = torch.softmax(logits.flatten(-2), dim=-1).unflatten(-1, (h, w))
    u = torch.arange(w, dtype=p.dtype, device=p.device) * stride + (stride - 1) / 2
    v = torch.arange(h, dtype=p.dtype, device=p.device) * stride + (stride - 1) / 2
    return torch.stack([(p.sum(-2) * u).sum(-1), (p.sum(-1) * v).sum(-1)], dim=-1)


def gaussian_targets(uv: torch.Tensor, h: int, w: int, stride: int, sigma: float) -> torch.Tensor:
    """(..., 2) pixels -> (..., h, w) normalised Gaussian heatmaps (sigma in cells)."""
    cu = (uv[..., 0] - (stride - 1) / 2) / stride
    cv = (uv[..., 1] - (stride - 1) / 2) / stride
    gu = torch.exp(-0.5 * ((torch.arange(w, device=uv.device) - cu[..., None]) / sigma) ** 2)  # (..., w)
    gv = torch.exp(-0.5 * ((torch.arange(h, device=uv.device) - cv[..., None]) / sigma) ** 2)  # (..., h)
    g = gv[..., :, None] * gu[..., None, :]
    return g / g.sum(dim=(-2, -1), keepdim=True).clamp_min(1e-12)


# -- the policy -----------------------------------------------------------------------------------


class LandmarkPolicy(nn.Module):
    """Detector + triangulation + control (see the module docstring)."""

    def __init__(self, cfg: Config, stats: Stats | None = None):
        super().__init__()
        self.cfg, self.stats = cfg, stats
        self.views, self.horizon = cfg.views, 1
        self.loss_parts = ("px", "ce", "vis")
        self.detector = Detector(cfg)
        self.controller: Controller | None = None

    def heatmaps(self, images: torch.Tensor, side: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """images (B, V, H, W) normalised, side (B,) -> logits (B, V, K, h, w), visibility logits (B, V, K)."""
        b, v, h, w = images.shape
        if v != len(self.views):
            raise ValueError(f"Expected {len(self.views)} views ({', '.join(self.views)}). Got {v} instead.")
        cond = (torch.arange(v, device=images.device)[None] * 2 + side[:, None]).reshape(-1)
        heat, vis = self.detector(images.reshape(b * v, 1, h, w), cond)
        return heat.unflatten(0, (b, v)), vis.unflatten(0, (b, v))

    def loss(self, batch: dict, train=None) -> tuple[torch.Tensor, dict]:
        """L1 of the soft-argmax pixels (in heatmap cells) + ce_weight x cross-entropy against
        Gaussian heatmaps, both on visible landmarks, + vis_weight x visibility BCE."""
        heat, vis_logit = self.heatmaps(batch["images"], batch["side"])
        s = self.cfg.stride
        uv = soft_argmax(heat, s)  # (B, V, K, 2)
        visible = batch["visible"]
        m = visible.to(uv.dtype)
        n = m.sum().clamp_min(1.0)
        err = (uv - batch["uv"]).abs().sum(-1)  # (B, V, K) L1, pixels
        l1 = (err * m).sum() / n
        px = (torch.linalg.vector_norm(uv - batch["uv"], dim=-1) * m).sum() / n  # mean distance, for the log
        target = gaussian_targets(batch["uv"], heat.shape[-2], heat.shape[-1], s, self.cfg.sigma)
        ce = -(target * torch.log_softmax(heat.flatten(-2), -1).unflatten(-1, heat.shape[-2:])).sum((-2, -1))
        ce = (ce * m).sum() / n
        vis = F.binary_cross_entropy_with_logits(vis_logit, m)
        loss = l1 / s + self.cfg.ce_weight * ce + self.cfg.vis_weight * vis
        return loss, {
            "loss": float(loss.detach()),
            "px": float(px.detach()),
            "ce": float(ce.detach()),
            "vis": float(vis.detach()),
        }

    def parameter_groups(self, train) -> list[dict]:
        return [{"params": list(self.parameters()), "lr": train.lr}]

    @torch.no_grad()
    def detect(self, images: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
        """images (V, H, W) -ln(I/I0) -> (V, K, 2) pixels and (V, K) visibility probabilities."""
        self.eval()
        device = next(self.parameters()).device
        x = torch.from_numpy(self.stats.normalise_images(images))[None].to(device)
        heat, vis = self.heatmaps(x, torch.tensor([side], device=device))
        return soft_argmax(heat, self.cfg.stride)[0].double().cpu().numpy(), torch.sigmoid(vis)[
            0
        ].double().cpu().numpy()

    def locate(self, obs) -> list[Sighting]:
        """Per landmark, where the views put it (``Sighting``): triangulated from the views that see
        it, the worst-fitting view dropped while its reprojection error exceeds ``reject_px``; when
        the views left share one direction, the landmark is only known to lie on their ray. The
        entry and target come from the crops alone when there are two (``anatomy_from_crops``). A
        landmark not fixed by the views above ``vis_threshold`` is tried with those above a fifth
        of it (the plan is in every view; the reprojection check then decides)."""
        uv, p = self.detect(obs.images, obs.side)
        crops = np.array([v.endswith("-crop") for v in obs.views])
        out = []
        for k in range(K):
            static = k in (ENTRY, TARGET)
            only = crops if static and self.cfg.anatomy_from_crops and crops.sum() >= 2 else np.ones(len(crops), bool)
            tri, use = self._triangulate(obs.projections, uv[:, k], (p[:, k] > self.cfg.vis_threshold) & only, static)
            if (
                tri is None
            ):  # not fixed at the threshold: the views that half-see it too, and let the reprojection judge
                tri, wider = self._triangulate(
                    obs.projections, uv[:, k], (p[:, k] > self.cfg.vis_threshold / 5) & only, static
                )
                use = wider if tri is not None else use
            out.append(Sighting(tri, use, uv[:, k]))
        return out

    def _triangulate(self, P: np.ndarray, uv: np.ndarray, seen: np.ndarray, static: bool):
        """(triangulation or None, views used) of one landmark from the views ``seen`` (V,) bool.

        When no view can go without losing the second direction, a moving landmark (tip,
        shaft) is left on the ray of the views that agree, and an anatomical one keeps its
        triangulation: its residual then weighs it down in the running average."""
        use = list(np.flatnonzero(seen))
        tri = None
        while len(use) >= 2:
            try:
                tri = triangulate(P[use], uv[use])
            except DegenerateViews:  # the views left fix no point
                return None, use
            if tri.baseline_deg < self.cfg.min_baseline_deg:
                return None, use
            worst = int(np.argmax(tri.residual_px))
            if tri.residual_px[worst] <= self.cfg.reject_px:
                break
            trial = use[:worst] + use[worst + 1 :]  # the view that disagrees most goes
            if len(trial) < 2 or baseline_deg(P[trial], tri.point) < self.cfg.min_baseline_deg:
                return (tri, use) if static else (None, trial)  # what is left sees it along one ray only
            use = trial
        return tri, use

    def reset(self) -> None:
        self.controller = None

    @property
    def done(self) -> bool:
        return self.controller is not None and self.controller.phase == "done"

    def chunk(self, obs) -> np.ndarray:
        """(1, 11): the next action, from this observation and what the policy has seen so far."""
        if self.controller is None:
            self.controller = Controller(self.cfg, self.stats, obs)
        return self.controller.step(self.locate(obs))[None]


Policy = LandmarkPolicy


@dataclass
class Sighting:
    """One landmark at one step: ``tri`` its triangulation (None when the views that see it
    do not fix it in 3-D), ``views`` the indices of the views used (or that see it),
    ``uv`` (V, 2) its detected pixels in every view."""

    tri: object
    views: list
    uv: np.ndarray


class Controller:
    """The closed-loop law of one rollout: state estimates and the phase logic."""

    def __init__(self, cfg: Config, stats: Stats, obs):
        self.cfg, self.stats, self.side = cfg, stats, obs.side
        self.P, self.views = obs.projections, obs.views
        self.size = obs.images.shape[-2:]  # (H, W)
        lat = [i for i, v in enumerate(obs.views) if v.startswith("lat")][0]
        self.right = obs.projections[lat, 2, :3] / np.linalg.norm(obs.projections[lat, 2, :3])  # the LAT beam
        self.phase, self.in_phase = "navigation", 0
        self.tip = self.rot = None  # estimated tip (3,) and cannula rotation (3, 3), world
        self.static = {ENTRY: [np.zeros(3), 0.0], TARGET: [np.zeros(3), 0.0]}  # weighted sums
        self.last = np.zeros(ACTION_DIM)
        self.direction_measured = False
        self.probed = 0.0  # mm advanced along the shaft while no view saw the tip

    # estimates
    def _point(self, k: int) -> np.ndarray | None:
        total, weight = self.static[k]
        return total / weight if weight > 0 else None

    def _update(self, seen: list) -> tuple[float, bool]:
        """Fold this step's sightings into the estimates; returns (the worst residual used, mm;
        whether the tip was triangulated this step)."""
        worst = 0.0
        for k in (ENTRY, TARGET):
            tri = seen[k].tri
            if tri is not None:
                w = 1.0 / (tri.residual_mm**2 + 0.25)
                self.static[k][0] = self.static[k][0] + w * tri.point
                self.static[k][1] += w
            if self.static[k][1] > 0:  # the average's spread: 1 / sqrt(sum of weights), mm
                worst = max(worst, 1.0 / np.sqrt(self.static[k][1]))
        entry, target = self._point(ENTRY), self._point(TARGET)
        tip_tri, shaft_tri = seen[TIP].tri, seen[SHAFT].tri
        # orientation: measured from tip and shaft, else carried from the last command, else the planned axis as prior
        d_meas = None
        if tip_tri is not None and shaft_tri is not None:
            d = tip_tri.point - shaft_tri.point
            d_meas = d / np.linalg.norm(d)
            worst = max(worst, shaft_tri.residual_mm)
        elif tip_tri is not None and seen[SHAFT].views:  # the shaft point on one ray: shaft_mm from the tip
            shaft = self._on_ray(seen[SHAFT], tip_tri.point, self.cfg.shaft_mm)
            if shaft is not None:
                d_meas = (tip_tri.point - shaft) / self.cfg.shaft_mm
        self.direction_measured = d_meas is not None
        a = self.last
        if self.rot is not None:
            rot_pred = self.rot @ Rotation.from_rotvec(a[3:6]).as_matrix()
            self.rot = rot_pred if d_meas is None else _align(rot_pred, _blend(rot_pred[:, 2], d_meas, self.cfg.filter))
        elif d_meas is not None:
            self.rot = _frame(d_meas, self.right)
        elif entry is not None and target is not None:
            self.rot = _frame(
                (target - entry) / np.linalg.norm(target - entry), self.right
            )  # the start is 5-25 deg off it
        # the tip: triangulated, else on the ray of the views that see it
        tip_pred = (
            None
            if self.tip is None
            else self.tip + (self.rot @ (a[0:3] + np.array([0.0, 0.0, a[6]])) if self.rot is not None else 0.0)
        )
        if tip_tri is not None:
            meas = tip_tri.point
            self.tip = meas if tip_pred is None else self.cfg.filter * tip_pred + (1 - self.cfg.filter) * meas
            return max(worst, tip_tri.residual_mm), True
        if seen[TIP].views:
            source, ray = self._ray(seen[TIP])
            others = [i for i in range(len(self.P)) if i not in seen[TIP].views]
            if tip_pred is not None:
                self.tip = source + ((tip_pred - source) @ ray) * ray
            if entry is not None and (tip_pred is None or self._inside(self.tip[None], others)[0]):
                # unseen by the other views, so not in their field: where the ray leaves it
                self.tip = self._outside(source, ray, others, entry)
        elif tip_pred is not None:
            self.tip = tip_pred
        return (max(worst, self.cfg.conf_mm) if self.tip is not None else np.inf), False

    def _ray(self, sighting: Sighting) -> tuple[np.ndarray, np.ndarray]:
        """(source, unit direction) of the ray through a landmark seen in one direction only,
        from the finest view that sees it (a crop comes after its full view)."""
        v = sighting.views[-1]
        ray = np.linalg.solve(self.P[v][:, :3], np.append(sighting.uv[v], 1.0))
        return camera_centres(self.P[v : v + 1])[0], ray / np.linalg.norm(ray)

    def _on_ray(self, sighting: Sighting, centre: np.ndarray, radius: float) -> np.ndarray | None:
        """The point of the landmark's ray at ``radius`` from ``centre``, on the source's side
        (the shaft runs back out of the patient, towards the AP source); None if it misses."""
        source, ray = self._ray(sighting)
        b = (source - centre) @ ray
        disc = b * b - ((source - centre) @ (source - centre) - radius * radius)
        if disc < 0:
            return None
        return source + (-b - np.sqrt(disc)) * ray

    def _inside(self, points: np.ndarray, views: list) -> np.ndarray:
        """(n,) bool: whether each world point (n, 3) falls inside the image of any of ``views``."""
        if not views:
            return np.zeros(len(points), bool)
        h = np.c_[points, np.ones(len(points))] @ self.P[views].transpose(0, 2, 1)  # (n_views, n, 3)
        front = h[..., 2] > 1.0
        uv = h[..., :2] / np.where(front, h[..., 2], 1.0)[..., None]
        height, width = self.size
        return (
            front & (uv[..., 0] > -0.5) & (uv[..., 0] < width - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < height - 0.5)
        ).any(axis=0)

    def _outside(self, source: np.ndarray, ray: np.ndarray, others: list, entry: np.ndarray) -> np.ndarray:
        """The tip seen along one ray only, placed where the ray enters the field of the views
        that do not see it, on the source's side: the cannula comes in from the skin, and the AP
        source is behind the patient. The point nearest the entry if the ray never crosses
        their field."""
        s = np.arange(0.0, 2000.0, 2.0)
        pts = source + s[:, None] * ray
        inside = self._inside(pts, others)
        if inside.any():
            return pts[max(int(np.argmax(inside)) - 1, 0)]
        return source + ((entry - source) @ ray) * ray

    # control
    def step(self, seen: list) -> np.ndarray:
        worst, measured = self._update(seen)
        entry, target = self._point(ENTRY), self._point(TARGET)
        a = np.zeros(ACTION_DIM)
        a[10] = self.side
        if self.tip is None and entry is not None and self.probed < self.cfg.probe_mm:
            # no view sees the tip: the start points into the patient, so advance along the shaft until one does
            step = min(0.5 * self.stats.step_mm, self.cfg.probe_mm - self.probed)
            self.probed += step
            a[2], a[7 + NAVIGATION] = step, 1.0
            self.last = a
            return a
        if (
            self.tip is None
            or self.rot is None
            or entry is None
            or target is None
            or not np.isfinite(worst)
            or self.phase == "done"
        ):
            a[7 + (INSERTION if self.phase in ("insertion", "done") else NAVIGATION)] = 1.0
            self.last = a
            return a  # nothing reliable to act on: hold still
        c = self.cfg
        scale = 1.0 / (1.0 + (worst / c.conf_mm) ** 2)  # confidence: a doubtful estimate, a small step
        axis = (target - entry) / np.linalg.norm(target - entry)
        err = entry - self.tip
        z = self.rot[:, 2]
        angle = float(np.arccos(np.clip(z @ axis, -1.0, 1.0)))
        budget = self.stats.phase_steps
        self.in_phase += 1
        if self.phase == "navigation" and measured:  # leave it only on a triangulated tip
            slack = 1.0 + self.in_phase / max(budget[0], 1)  # the tolerance widens once the phase runs long
            if np.linalg.norm(err) <= c.tol_mm * slack:
                self.phase, self.in_phase = "orientation", 1
        if self.phase == "orientation" and self.direction_measured:  # leave it only on a measured shaft
            slack = 1.0 + self.in_phase / max(budget[1], 1)
            if angle <= np.deg2rad(c.tol_deg) * slack and np.linalg.norm(err) <= 2 * c.tol_mm * slack:
                self.phase, self.in_phase = "insertion", 1
        move = np.zeros(3)
        turn = np.zeros(3)
        if self.phase == "navigation":
            move = _limit(c.gain * err, self.stats.step_mm * scale)
            a[7 + NAVIGATION] = 1.0
        elif self.phase == "orientation":
            if np.linalg.norm(err) > c.tol_mm:  # the entry estimate still settles: small corrections
                move = _limit(c.gain * err, 0.25 * self.stats.step_mm * scale)
            n = np.cross(z, axis)
            if np.linalg.norm(n) > 1e-12:
                turn = n / np.linalg.norm(n) * min(c.gain * angle, self.stats.step_rad * scale)
            a[7 + ORIENTATION] = 1.0
        else:  # insertion: along the shaft only, to the estimated target depth
            left = float(np.linalg.norm(target - entry) - (self.tip - entry) @ axis)
            a[7 + INSERTION] = 1.0
            if left <= 0.25 or self.in_phase > 2 * max(budget[2], 1):
                self.phase = "done"
            else:
                a[6] = min(max(c.gain * left, 0.25), self.stats.insert_mm * max(scale, 0.25), left)
        a[0:3] = self.rot.T @ move
        a[3:6] = self.rot.T @ turn
        self.last = a
        return a


def _blend(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """Unit vector between unit ``a`` (weight w) and ``b`` (weight 1 - w)."""
    v = w * a + (1 - w) * b
    return v / np.linalg.norm(v)


def _limit(v: np.ndarray, most: float) -> np.ndarray:
    n = np.linalg.norm(v)
    return v if n <= most else v * (most / n)


def _frame(z: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(3, 3) rotation with third column ``z`` and first column as near ``right`` as is orthogonal."""
    x = right - (right @ z) * z
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _align(rot: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``rot`` turned by the smallest rotation that takes its third column onto unit ``z``."""
    n = np.cross(rot[:, 2], z)
    s, cos = np.linalg.norm(n), float(np.clip(rot[:, 2] @ z, -1.0, 1.0))
    if s < 1e-12:
        return rot
    return Rotation.from_rotvec(n / s * np.arctan2(s, cos)).as_matrix() @ rot
