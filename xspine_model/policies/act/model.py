"""ACT's network: the ResNet18 backbone's tokens, the CVAE transformer and its loss (the module
docstring of ``policies.act`` says what it is and where it departs from the original)."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from xspine_data.anatomy.levels import procedure_index
from xspine_data.motion import NAVIGATION

from ...datasets.windows import Stats
from ..landmarks import K
from ..landmarks.config import TIP
from .backbone import LandmarkBackbone
from .config import Config
from .geometry import DIRECTION_FEATURES, GEOMETRY_FEATURES
from .geometry import features as geometry_features
from .memory import Memory, frame_estimates
from .resnet import ResNet18
from .sightings import GHOST_STEPS, GhostCheck, navigating, standing, tip_move
from .tokens import CAMERA_FEATURES, camera_features


def sine_2d(h: int, w: int, dim: int) -> torch.Tensor:
    """(h * w, dim) sine / cosine position code over rows and columns (DETR's, normalised to [0, 2 pi])."""
    quarter = dim // 4
    freqs = 10000.0 ** (-torch.arange(quarter, dtype=torch.float32) / max(quarter, 1))
    ys = (torch.arange(h, dtype=torch.float32) + 0.5) / h * 2 * math.pi
    xs = (torch.arange(w, dtype=torch.float32) + 0.5) / w * 2 * math.pi
    py = ys[:, None] * freqs[None]  # (h, q)
    px = xs[:, None] * freqs[None]  # (w, q)
    code = torch.cat(
        [
            py.sin()[:, None].expand(h, w, quarter),
            py.cos()[:, None].expand(h, w, quarter),
            px.sin()[None].expand(h, w, quarter),
            px.cos()[None].expand(h, w, quarter),
        ],
        dim=-1,
    )
    out = torch.zeros(h, w, dim)
    out[..., : 4 * quarter] = code
    return out.reshape(h * w, dim)


def sine_1d(n: int, dim: int) -> torch.Tensor:
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    half = dim // 2
    freqs = 10000.0 ** (-torch.arange(half, dtype=torch.float32) / max(half, 1))
    out = torch.zeros(n, dim)
    out[:, 0 : 2 * half : 2] = torch.sin(pos * freqs)
    out[:, 1 : 2 * half : 2] = torch.cos(pos * freqs)
    return out


def _mlp(n_in: int, d: int) -> nn.Sequential:
    """Numbers -> a token: two layers, so that a token can hold differences of its inputs (a tip's
    pixel minus the entry's) without attention having to form them between tokens."""
    return nn.Sequential(nn.Linear(n_in, d), nn.ReLU(), nn.Linear(d, d))


def _encoder(cfg: Config, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(
        cfg.hidden, cfg.heads, cfg.feedforward, cfg.dropout, activation="relu", batch_first=True, norm_first=True
    )
    return nn.TransformerEncoder(layer, layers, norm=nn.LayerNorm(cfg.hidden), enable_nested_tensor=False)


class ACT(nn.Module):
    """The ACT policy (``policies.KINDS["act"]``); ``stats`` normalise its inputs and outputs."""

    def __init__(self, cfg: Config, stats: Stats | None = None):
        super().__init__()
        self.cfg, self.stats = cfg, stats
        self.views, self.horizon = cfg.views, cfg.chunk
        self.ensemble_m = cfg.ensemble_m  # what its rollouts ensemble with unless told otherwise
        self.loss_parts = ("l1", "kl")
        d = cfg.hidden
        if cfg.recipe:
            if stats is None or not stats.backbone:
                raise ValueError("ACT's recipe needs statistics that describe its landmark backbone (train_stats).")
            self.backbone = LandmarkBackbone(stats.backbone, cfg.views)
        else:
            self.backbone = ResNet18(cfg.backbone_width)
        self.input_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        self.view_embed = nn.Embedding(len(cfg.views), d)
        if cfg.recipe:  # per landmark (u, v) in [-1, 1], visibility, spread / width; per view its calibration
            n_all = len(cfg.views) * (K * 4 + CAMERA_FEATURES)
            self.landmark_view = _mlp(K * 4, d)  # one token per view: its K landmarks
            self.landmark_all = _mlp(n_all, d)  # one token of every view's read-out and calibration
            self.landmark_pos = nn.Embedding(1, d)
            self.camera_proj = nn.Linear(CAMERA_FEATURES, d)
        if cfg.geometry:  # this frame's and the memory's features, with the step's and the turn's directions
            self.lat_index = next(i for i, v in enumerate(cfg.views) if v.startswith("lat"))
            self.geometry = _mlp(2 * (GEOMETRY_FEATURES + DIRECTION_FEATURES), d)
            self.geometry_pos = nn.Embedding(1, d)
        self.side_embed = nn.Embedding(2, d)
        self.latent_proj = nn.Linear(cfg.latent, d)
        self.extra_pos = nn.Embedding(2, d)  # positions of the latent and side tokens
        self.encoder = _encoder(cfg, cfg.encoder_layers)
        dec = nn.TransformerDecoderLayer(
            d, cfg.heads, cfg.feedforward, cfg.dropout, activation="relu", batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(dec, cfg.decoder_layers, norm=nn.LayerNorm(d))
        self.queries = nn.Embedding(cfg.chunk, d)
        self.head = nn.Linear(d, cfg.action_dim)
        # CVAE encoder
        self.vae_cls = nn.Embedding(1, d)
        self.vae_side = nn.Embedding(2, d)
        self.vae_action = nn.Linear(cfg.action_dim, d)
        self.vae = _encoder(cfg, cfg.vae_layers)
        self.vae_out = nn.Linear(d, 2 * cfg.latent)
        self.register_buffer("vae_pos", sine_1d(cfg.chunk + 2, d), persistent=False)
        self.ap_views = [i for i, v in enumerate(cfg.views) if v.startswith("ap")]  # the tip's two directions
        self.lat_views = [i for i, v in enumerate(cfg.views) if v.startswith("lat")]
        self.reset()  # a rollout's state: the running entry and target, the probe

    def encode_latent(
        self, actions: torch.Tensor, mask: torch.Tensor, side: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """actions (B, H, A) normalised, mask (B, H) True = real step, side (B,) -> mu, logvar (B, latent)."""
        b = actions.shape[0]
        tokens = torch.cat(
            [self.vae_cls.weight.expand(b, 1, -1), self.vae_side(side)[:, None], self.vae_action(actions)], dim=1
        )
        tokens = tokens + self.vae_pos[None]
        pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=mask.device), ~mask], dim=1)
        out = self.vae(tokens, src_key_padding_mask=pad)
        mu, logvar = self.vae_out(out[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def forward(
        self,
        images: torch.Tensor,
        side: torch.Tensor,
        actions: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        cameras: torch.Tensor | None = None,
        projections: torch.Tensor | None = None,
        memory: torch.Tensor | None = None,
        encoded: dict | None = None,
        level: torch.Tensor | None = None,
    ):
        """images (B, V, H, W) normalised; side (B,) long; level (B,) long, the treated level's index
        (what a level-conditioned landmark backbone reads; ACT's own tokens do not); training:
        actions (B, chunk, A), mask (B, chunk);
        the recipe's: cameras (B, V, 14) (``tokens.camera_features``); with its geometry (``Config.geometry``)
        projections (B, V, 3, 4), the views' matrices as the images sit, and memory (B, 2, 3), the
        running entry and target (``policies.act.memory``). ``encoded``: the landmark backbone's
        outputs already computed (``encode``; the recipe's cached windows), in place of the images
        (then None).

        Returns (predicted actions (B, chunk, A), mu, logvar); mu, logvar are None at inference (z = 0)."""
        if encoded is None:
            if images.shape[1] != len(self.cfg.views):
                names = ", ".join(self.cfg.views)
                raise ValueError(f"Expected {len(self.cfg.views)} views ({names}). Got {images.shape[1]} instead.")
            encoded = self.encode(images, side, level)
        b, v = side.shape[0], len(self.cfg.views)
        marks = geo = None
        if self.cfg.recipe:
            raw, uv, vis, spr = (encoded[k] for k in ("features", "uv", "vis", "spread"))
            h, w = (int(n) for n in encoded["image_size"])
            raw = raw.flatten(0, 1)
            scale = uv.new_tensor([w, h])
            marks = torch.cat([uv / scale * 2 - 1, vis[..., None], (spr / w)[..., None]], dim=-1)
        else:
            raw = encoded["features"].flatten(0, 1)
        feats = self.input_proj(raw)  # (B V, d, h', w')
        _, d, fh, fw = feats.shape
        tokens = feats.flatten(2).transpose(1, 2).reshape(b, v, fh * fw, d)
        pos = sine_2d(fh, fw, d).to(tokens)
        tokens = tokens + pos[None, None] + self.view_embed.weight[None, :, None]
        tokens = [tokens.reshape(b, v * fh * fw, d)]
        if self.cfg.recipe and cameras is None:
            raise ValueError("Expected cameras (B, V, 14) for ACT's recipe. Got none.")
        if self.cfg.geometry:
            if projections is None or memory is None:
                raise ValueError("Expected projections (B, V, 3, 4) and memory (B, 2, 3) for ACT's geometry. Got none.")
            read, frames = geometry_features(
                uv,
                vis,
                projections,
                self.lat_index,
                self.backbone.cfg.shaft_mm,
                memory,
                directions=True,
                shaft_ray=True,
                frames=True,  # the action frames from the same triangulation
            )
            geo = self.geometry(read)
            tokens.append(geo[:, None] + self.geometry_pos.weight[None])
        if marks is not None:  # what the detector read, per view and over all views (with their calibrations)
            tokens.append(self.landmark_view(marks.flatten(2)) + self.view_embed.weight[None])
            every = torch.cat([marks.flatten(1), cameras.flatten(1)], dim=1)
            tokens.append(self.landmark_all(every)[:, None] + self.landmark_pos.weight[None])
            tokens.append(self.camera_proj(cameras) + self.view_embed.weight[None])
        tokens = torch.cat(tokens, dim=1)
        if actions is not None:
            mu, logvar = self.encode_latent(actions, mask, side)
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        else:
            mu = logvar = None
            z = torch.zeros(b, self.cfg.latent, device=tokens.device, dtype=tokens.dtype)
        extra = torch.stack([self.latent_proj(z), self.side_embed(side)], dim=1) + self.extra_pos.weight[None]
        context = self.encoder(torch.cat([extra, tokens], dim=1))
        queries = self.queries.weight[None].expand(b, -1, -1)
        if geo is not None:
            queries = queries + geo[:, None]
        out = self.head(self.decoder(queries, context))
        if geo is not None:
            out = self.into_cannula_frame(out, frames)
        return out, mu, logvar

    def into_cannula_frame(self, out: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """The recipe's geometry: the head's (B, H, A) normalised actions whose translation and turn
        are in ``frames`` (B, 2, 3, 3) (``geometry.action_frames``), each in units of the largest of
        its three action stds (the roll's is the std floor) -> the same actions in the cannula's
        frame, normalised as the labels are."""
        mean = out.new_tensor(self.stats.action_mean)
        std = out.new_tensor(self.stats.action_std)
        parts = []
        for k, dims in enumerate((slice(0, 3), slice(3, 6))):
            local = out[..., dims] * std[dims].max()  # physical units, in the frame
            moved = torch.einsum("bij,bhj->bhi", frames[:, k].to(out), local)
            parts.append((moved - mean[dims]) / std[dims])
        return torch.cat([*parts, out[..., 6:]], dim=-1)

    def encode(self, images: torch.Tensor, side: torch.Tensor, level: torch.Tensor | None = None) -> dict:
        """The image encoder's outputs on images (B, V, H, W): "features" (B, V, C, h, w) at 1/32 of
        the view, and with a landmark backbone its read-out ("uv" (B, V, K, 2) px, "vis", "spread"
        (B, V, K)) and "image_size" (H, W)."""
        b, v, h, w = images.shape
        if not self.cfg.recipe:
            return {"features": self.backbone(images.reshape(b * v, 1, h, w)).unflatten(0, (b, v))}
        raw, uv, vis, spr = self.backbone(images, side, level)  # (B, V, C, h', w'), (B, V, K, ...)
        raw = nn.functional.avg_pool2d(raw.flatten(0, 1), 2)  # 1/16 -> 1/32 of the view, as the ResNet's
        return {"features": raw.unflatten(0, (b, v)), "uv": uv, "vis": vis, "spread": spr, "image_size": (h, w)}

    # -- the policy interface (``xspine_model.policies``) --
    def loss(self, batch: dict, train) -> tuple[torch.Tensor, dict]:
        """Masked L1 + ``train.kl_weight`` x KL on a batch of ``dataset`` windows (of images, or of
        the cached backbone outputs that the recipe trains on)."""
        encoded = None
        if "features" in batch:
            encoded = {k: batch[k] for k in ("features", "uv", "vis", "spread")}
            encoded["image_size"] = batch["image_size"][0]
        pred, mu, logvar = self(
            batch.get("images"),
            batch["side"],
            batch["actions"],
            batch["mask"],
            batch.get("cameras"),
            batch.get("projections"),
            batch.get("memory"),
            encoded,
            batch.get("level"),
        )
        return act_loss(pred, batch["actions"], batch["mask"], mu, logvar, train.kl_weight)

    def parameter_groups(self, train) -> list[dict]:
        """The backbone at its own learning rate (ACT's), the rest at ``lr``; the recipe's frozen
        detector is not optimised at all."""
        backbone = [p for n, p in self.named_parameters() if n.startswith("backbone.") and p.requires_grad]
        others = [p for n, p in self.named_parameters() if not n.startswith("backbone.")]
        groups = [{"params": others, "lr": train.lr}, {"params": backbone, "lr": train.backbone_lr}]
        return [g for g in groups if g["params"]]

    def reset(self) -> None:
        """A new rollout: ACT keeps no state between queries (the rollout's ensembler does), except
        the recipe's running entry and target, the tip's ghosts, and with ``probe_mm`` whether the
        tip has been seen and how far it probed."""
        self.memory = Memory()
        self.ghosts = GhostCheck(self.backbone.cfg.vis_threshold) if self.cfg.recipe else None
        self.since = [np.zeros(3), True]  # the commanded tip move since the last query, all navigation
        self.tip_seen, self.in_view, self.probed = False, 0, 0.0  # the probe's
        self.still = 0  # executed insertion actions in a row without motion (the stop's)
        self.plan: np.ndarray | None = None  # ``check_shots``: the chunk of the last shot, and its steps executed
        self.into, self.shots_left = 0, None

    def executed(self, action: np.ndarray) -> None:
        """The rollout's word on the action it executed (after the ensembler; the expert's in a
        DAgger round that mixes it in): what the motion check compares the tip's motion with,
        and what the stop counts (``[model] stop_mm``, ``stop_deg``, ``stop_steps``)."""
        self.since[0] = self.since[0] + tip_move(action)
        self.since[1] = self.since[1] and navigating(action)
        self.still = self.still + 1 if standing(action, self.cfg.stop_mm, self.cfg.stop_deg) else 0

    @property
    def wants_shot(self) -> bool:
        """Whether the next query needs a bi-plane shot: always, unless ``check_shots``; then at the
        start, where the chunk of the last shot predicts a phase change at the next step (its phase
        flags, learned from the expert's), and when that chunk has run out; never with no shot left
        (it finishes the chunk, then stands)."""
        if not self.cfg.check_shots or self.plan is None:
            return True
        if self.shots_left == 0:
            return False
        if self.into >= len(self.plan):
            return True
        phases = np.argmax(self.plan[:, 7:10], axis=1)
        return bool(phases[self.into] != phases[self.into - 1])

    def _blind(self) -> np.ndarray:
        """(H, 11) for a query without a shot (``check_shots``): the rest of the last shot's chunk,
        padded with standing actions of its last phase (which ACT's stop reads as an end)."""
        rest = self.plan[self.into :]
        out = np.zeros((self.horizon, self.cfg.action_dim))
        out[:, 7:] = self.plan[-1, 7:]
        out[: len(rest)] = rest
        self.into += 1
        return out

    @property
    def done(self) -> bool:
        """ACT's own stop: ``stop_steps`` executed insertion actions in a row stood still."""
        return self.cfg.stop_steps > 0 and self.still >= self.cfg.stop_steps

    def sightings(self, uv: torch.Tensor, vis: torch.Tensor) -> torch.Tensor:
        """This frame's tip read-out uv (V, K, 2), vis (V, K) -> vis with ghost tips at 0 (the
        recipe's motion check, ``policies.act.sightings``; the study's ACT reads no tip)."""
        if self.ghosts is None:
            return vis
        move, nav = self.since
        self.since = [np.zeros(3), True]
        ghost = self.ghosts.add(uv[:, TIP].double().numpy(), vis[:, TIP].double().numpy(), move, nav)
        vis = vis.clone()
        vis[torch.from_numpy(ghost), TIP] = 0.0
        return vis

    def probe(self, vis: torch.Tensor, side: int) -> np.ndarray | None:
        """``probe_mm``: this query's chunk (H, 11) in physical units, or None for the network's.
        It probes (every step half the expert's largest navigation step, along the shaft: the
        action's z) while an AP or a LAT view lacks the tip in this frame's visibilities ``vis``
        (V, K) (ghosts zeroed), until both directions (a view ablation's one) have seen it for
        ``GHOST_STEPS`` frames in a row (a ghost passes for a sighting until the motion check has
        had a window to catch it), and for at most ``probe_mm`` in a rollout."""
        if self.cfg.probe_mm <= 0 or self.tip_seen:
            return None
        seen = (vis[:, TIP] > self.backbone.cfg.vis_threshold).numpy()
        if all(seen[d].any() for d in (self.ap_views, self.lat_views) if d):  # each direction ACT has
            self.in_view += 1
            self.tip_seen = self.in_view >= GHOST_STEPS
            return None
        self.in_view = 0
        if self.probed >= self.cfg.probe_mm:
            return None
        step = min(0.5 * float(self.backbone.stats.step_mm), self.cfg.probe_mm - self.probed)
        self.probed += step
        out = np.zeros((self.horizon, self.cfg.action_dim))
        out[:, 2], out[:, 7 + NAVIGATION], out[:, 10] = step, 1.0, side
        return out

    @torch.no_grad()
    def chunk(self, obs) -> np.ndarray:
        """(chunk, 11) actions in physical units for one observation (z = 0); without images (no
        shot, ``check_shots``) the rest of the last shot's chunk."""
        self.shots_left = obs.shots_left
        if obs.images is None:
            if self.plan is None:
                raise ValueError("ACT was queried without images before its first shot.")
            return self._blind()
        out = self._chunk(obs)
        self.plan, self.into = out, 1
        return out

    def _chunk(self, obs) -> np.ndarray:
        self.eval()
        device = next(self.parameters()).device
        x = torch.from_numpy(self.stats.normalise_images(obs.images))[None]
        cams = None
        if self.cfg.recipe:
            cams = torch.from_numpy(camera_features(obs.projections, obs.images.shape[-2:]))[None].to(device)
        proj = torch.from_numpy(obs.projections)[None].to(device) if self.cfg.geometry else None
        side = torch.tensor([obs.side], device=device)
        level = None if obs.level is None else torch.tensor([procedure_index(obs.level)], device=device)
        encoded = self.encode(x.to(device), side, level)
        if self.cfg.recipe:
            encoded["vis"] = self.sightings(encoded["uv"][0].cpu(), encoded["vis"][0].cpu())[None].to(device)
        held = None
        if self.cfg.geometry:  # this frame's entry and target folded into the rollout's averages
            points, w = frame_estimates(encoded["uv"], encoded["vis"], proj)
            held = self.memory.add(points[0].cpu(), w[0].cpu())[None].to(device)
        if self.cfg.probe_mm > 0 and (probing := self.probe(encoded["vis"][0].cpu(), obs.side)) is not None:
            return probing
        pred, _, _ = self(None, side, cameras=cams, projections=proj, memory=held, encoded=encoded)
        return self.stats.denormalise_actions(pred[0].cpu().numpy())


def act_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    mu: torch.Tensor,
    logvar: torch.Tensor,
    kl_weight: float,
) -> tuple[torch.Tensor, dict]:
    """Masked L1 (mean over valid steps and action dims) + kl_weight x KL; returns (loss, parts)."""
    m = mask.to(pred.dtype)[..., None]
    l1 = (torch.abs(pred - target) * m).sum() / (m.sum() * pred.shape[-1]).clamp_min(1.0)
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=-1).mean()
    loss = l1 + kl_weight * kl
    return loss, {"l1": float(l1.detach()), "kl": float(kl.detach()), "loss": float(loss.detach())}
