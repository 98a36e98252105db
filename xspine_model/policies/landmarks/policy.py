"""The landmark policy itself: the detector's readout, triangulation through the views' projection
matrices with view rejection, and the controller that turns the estimates into actions."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from xspine_data.geometry.triangulate import DegenerateViews, baseline_deg, triangulate

from .config import ENTRY, TARGET, Config, K, Stats, level_index, level_name
from .controller import Controller, Sighting
from .detector import Detector, conditioning, gaussian_targets, log_prior, soft_argmax


class LandmarkPolicy(nn.Module):
    """Detector + triangulation + control (see the module docstring)."""

    def __init__(self, cfg: Config, stats: Stats | None = None):
        super().__init__()
        self.cfg, self.stats = cfg, stats
        self.views, self.horizon = cfg.views, 1
        self.loss_parts = ("px", "ce", "vis")
        self.detector = Detector(cfg)
        self.controller: Controller | None = None
        self._prior: dict = {}  # (side, level, shape) -> (V, K, h, w) log prior, built at the first detect

    def heatmaps(
        self, images: torch.Tensor, side: torch.Tensor, level: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """images (B, V, H, W) normalised, side (B,), level (B,) the treated level's index -> logits
        (B, V, K, h, w), visibility logits (B, V, K)."""
        b, v, h, w = images.shape
        if v != len(self.views):
            raise ValueError(f"Expected {len(self.views)} views ({', '.join(self.views)}). Got {v} instead.")
        views = torch.arange(v, device=images.device)
        cond, lcond = conditioning(views, side, level)
        heat, vis = self.detector(images.reshape(b * v, 1, h, w), cond, lcond)
        return heat.unflatten(0, (b, v)), vis.unflatten(0, (b, v))

    def loss(self, batch: dict, train=None) -> tuple[torch.Tensor, dict]:
        """L1 of the soft-argmax pixels (in heatmap cells) + ce_weight x cross-entropy against
        Gaussian heatmaps, both on visible landmarks, + vis_weight x visibility BCE."""
        heat, vis_logit = self.heatmaps(batch["images"], batch["side"], batch.get("level"))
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
    def detect(self, images: np.ndarray, side: int, level: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """images (V, H, W) -ln(I/I0) of the treated ``level`` -> (V, K, 2) pixels and (V, K)
        visibility probabilities; the entry's and target's heatmaps weighed by the level prior
        (``Config.prior_widen``); the level is needed."""
        self.eval()
        device = next(self.parameters()).device
        x = torch.from_numpy(self.stats.normalise_images(images))[None].to(device)
        lv = torch.tensor([level_index(level)], device=device)
        heat, vis = self.heatmaps(x, torch.tensor([side], device=device), lv)
        heat = heat[0].double().cpu()
        prior = self.stats.prior_of(side, level) if self.cfg.prior_widen > 0 else None
        if prior:
            key = (int(side), level_name(level), heat.shape)
            if key not in self._prior:
                self._prior[key] = log_prior(
                    prior, self.views, K, *heat.shape[-2:], self.cfg.stride, self.cfg.prior_widen
                )
            heat = heat + self._prior[key]
        return soft_argmax(heat, self.cfg.stride).numpy(), torch.sigmoid(vis)[0].double().cpu().numpy()

    def locate(self, obs) -> list[Sighting]:
        """Per landmark, where the views put it (``Sighting``): triangulated from the views that see
        it, the worst-fitting view dropped while its reprojection error exceeds ``reject_px``; when
        the views left share one direction, the landmark is only known to lie on their ray. The
        entry and target come from the crops alone when there are two (``anatomy_from_crops``). A
        landmark not fixed by the views above ``vis_threshold`` is tried with those above a fifth
        of it (the plan is in every view; the reprojection check then decides)."""
        uv, p = self.detect(obs.images, obs.side, obs.level)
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

    @property
    def wants_shot(self) -> bool:
        """Whether the next step needs a new bi-plane shot: always, unless ``check_shots``; then at
        the start and where the controller asks for one (``Controller.wants_shot``), never once the
        budget is spent (it finishes on its own estimates)."""
        c = self.controller
        return not self.cfg.check_shots or c is None or (c.shots_left != 0 and c.wants_shot)

    def chunk(self, obs) -> np.ndarray:
        """(1, 11): the next action, from this observation and what the policy has seen so far; an
        observation without images (no new shot) moves on the policy's own estimates."""
        if self.controller is None:
            self.controller = Controller(self.cfg, self.stats, obs)
        self.controller.shots_left = obs.shots_left
        return self.controller.step(None if obs.images is None else self.locate(obs))[None]
