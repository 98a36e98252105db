"""The landmark detector: a small U-Net shared by the views, one heatmap per landmark, read out by
soft-argmax (sub-pixel), with a visibility logit per landmark."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from xspine_data.dataset import LANDMARKS

from .config import LEVELS, Config, K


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
    bottleneck and again before the heatmap head (the sum of a (view, side) and a (view,
    treated level) embedding); a global-context vector (the
    bottleneck's mean) is added at the bottleneck so every cell knows the whole view."""

    def __init__(self, cfg: Config):
        super().__init__()
        w, self.stride = cfg.width, cfg.stride
        self.highpass_px = cfg.highpass_channel_px  # > 0: the view's high-pass as a second channel
        cin = 2 if self.highpass_px > 0 else 1
        self.down = nn.ModuleList(
            [_block(cin, w, 2), _block(w, 2 * w, 2), _block(2 * w, 4 * w, 2), _block(4 * w, 8 * w, 2)]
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
        # (view, level) -> scale, shift, added to the (view, side) ones
        self.level_low = nn.Embedding(len(cfg.views) * len(LEVELS), 2 * 8 * w)
        self.level_high = nn.Embedding(len(cfg.views) * len(LEVELS), 2 * out)
        for emb in (self.film_low, self.film_high, self.level_low, self.level_high):  # the identity (scale 1, shift 0)
            nn.init.zeros_(emb.weight)

    @staticmethod
    def _film(x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        scale, shift = emb.chunk(2, dim=-1)
        return x * (1 + scale[..., None, None]) + shift[..., None, None]

    def forward(self, x: torch.Tensor, cond: torch.Tensor, level: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (N, 1, H, W) normalised; cond (N,) long = view index x 2 + side; level (N,) long = view
        index x ``len(LEVELS)`` + the treated level's index (``conditioning``).
        Returns heatmap logits (N, K, H / stride, W / stride) and visibility logits (N, K)."""
        heat, vis, _ = self.encode(x, cond, level)
        return heat, vis

    def encode(
        self, x: torch.Tensor, cond: torch.Tensor, level: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``forward``'s heatmap and visibility logits, and the conditioned bottleneck features
        (N, 8 w, H / 16, W / 16) they come from (what ACT's image tokens are made of when a
        landmark run is its backbone, ``policies.act``)."""
        if level is None:
            raise ValueError("the landmark detector is conditioned on the treated level; none given")
        if self.highpass_px > 0:
            x = torch.cat([x, x - gaussian_blur(x, self.highpass_px)], dim=1)
        low = self.film_low(cond) + self.level_low(level)
        high = self.film_high(cond) + self.level_high(level)
        skips = []
        for level in self.down:
            x = level(x)
            skips.append(x)
        x = x + self.context(x.mean(dim=(2, 3)))[..., None, None]  # (N, 8w, H/16, W/16)
        x = bottleneck = self._film(x, low)
        vis = self.vis(x.mean(dim=(2, 3)))
        for block, skip in ((self.up3, skips[2]), (self.up2, skips[1]), (self.up1, skips[0])):
            if block is None:
                break
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = block(torch.cat([x, skip], dim=1))
        x = self._film(x, high)
        return self.heat(x), vis, bottleneck


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """(N, 1, H, W) blurred by a Gaussian of sd ``sigma`` pixels, the border extended (scipy's
    ``ndimage.gaussian_filter(mode="nearest")``, truncated at 4 sd as it is; tested against it).
    Separable, in the model, so that training and rollouts, the landmark policy and ACT's backbone
    give the detector the same channel."""
    r = max(1, int(4.0 * sigma + 0.5))
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    g = torch.exp(-0.5 * (t / sigma) ** 2)
    g = g / g.sum()
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), g.view(1, 1, 1, -1))
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), g.view(1, 1, -1, 1))


def conditioning(view_index: torch.Tensor, side: torch.Tensor, level: torch.Tensor | None):
    """view_index (V,) of the detector's views, side (B,), level (B,) -> the ``Detector``'s (B V,)
    (view, side) and (view, level) indices of a batch's images, flattened batch-major (the second
    None without a level, which the detector refuses)."""
    cond = (view_index[None] * 2 + side[:, None]).reshape(-1)
    if level is None:
        return cond, None
    return cond, (view_index[None] * len(LEVELS) + level[:, None]).reshape(-1)


def soft_argmax(logits: torch.Tensor, stride: int) -> torch.Tensor:
    """(..., h, w) heatmap logits -> (..., 2) expected pixel (u, v) of the softmax (DSNT's readout).

    Cell (i, j) covers image pixels [j s, (j + 1) s) of a stride-s map, so its
    centre is pixel j s + (s - 1) / 2 (pixel centres at integers)."""
    h, w = logits.shape[-2:]
    p = torch.softmax(logits.flatten(-2), dim=-1).unflatten(-1, (h, w))
    u = torch.arange(w, dtype=p.dtype, device=p.device) * stride + (stride - 1) / 2
    v = torch.arange(h, dtype=p.dtype, device=p.device) * stride + (stride - 1) / 2
    return torch.stack([(p.sum(-2) * u).sum(-1), (p.sum(-1) * v).sum(-1)], dim=-1)


def spread(logits: torch.Tensor, stride: int) -> torch.Tensor:
    """(..., h, w) heatmap logits -> (...,) the softmax's RMS distance from its soft-argmax, in
    pixels: how sure the read-out is (0 for all mass in one cell)."""
    h, w = logits.shape[-2:]
    p = torch.softmax(logits.flatten(-2), dim=-1).unflatten(-1, (h, w))
    u = torch.arange(w, dtype=p.dtype, device=p.device) * stride + (stride - 1) / 2
    v = torch.arange(h, dtype=p.dtype, device=p.device) * stride + (stride - 1) / 2
    pu, pv = p.sum(-2), p.sum(-1)
    mu, mv = (pu * u).sum(-1, keepdim=True), (pv * v).sum(-1, keepdim=True)
    var = (pu * (u - mu) ** 2).sum(-1) + (pv * (v - mv) ** 2).sum(-1)
    return var.clamp_min(0.0).sqrt()


def log_prior(prior: dict, views, k: int, h: int, w: int, stride: int, widen: float) -> torch.Tensor:
    """(V, k, h, w) log of the Gaussian prior of each landmark's position (``Stats.prior``:
    {view: {landmark: [mean u, mean v, sd u, sd v]}} in pixels), its sd times ``widen``, on the
    cells of a stride-``stride`` map; 0 where a view or landmark has no prior."""
    out = torch.zeros(len(views), k, h, w, dtype=torch.float64)
    u = torch.arange(w, dtype=torch.float64) * stride + (stride - 1) / 2
    v = torch.arange(h, dtype=torch.float64) * stride + (stride - 1) / 2
    for i, view in enumerate(views):
        for j, mark in enumerate(LANDMARKS[:k]):
            if mark in prior.get(view, {}):
                mu_u, mu_v, sd_u, sd_v = prior[view][mark]
                out[i, j] = -0.5 * (
                    ((u[None] - mu_u) / (widen * sd_u)) ** 2 + ((v[:, None] - mu_v) / (widen * sd_v)) ** 2
                )
    return out


def gaussian_targets(uv: torch.Tensor, h: int, w: int, stride: int, sigma: float) -> torch.Tensor:
    """(..., 2) pixels -> (..., h, w) normalised Gaussian heatmaps (sigma in cells)."""
    cu = (uv[..., 0] - (stride - 1) / 2) / stride
    cv = (uv[..., 1] - (stride - 1) / 2) / stride
    gu = torch.exp(-0.5 * ((torch.arange(w, device=uv.device) - cu[..., None]) / sigma) ** 2)  # (..., w)
    gv = torch.exp(-0.5 * ((torch.arange(h, device=uv.device) - cv[..., None]) / sigma) ** 2)  # (..., h)
    g = gv[..., :, None] * gu[..., None, :]
    return g / g.sum(dim=(-2, -1), keepdim=True).clamp_min(1e-12)


def with_level_film(tensors: dict) -> dict:
    """A checkpoint's tensors with the (view, level) FiLM of every detector in them (keys ending
    ``film_low.weight``) added at its start, zero, where the run was trained before the level
    conditioned every detector (2026-12-24): such a detector then reads exactly as it was trained."""
    out = dict(tensors)
    for key, low in tensors.items():
        if not key.endswith("film_low.weight"):
            continue
        stem = key[: -len("film_low.weight")]
        views = low.shape[0] // 2  # (view, side) rows
        for name, like in (("level_low.weight", low), ("level_high.weight", tensors[stem + "film_high.weight"])):
            if stem + name not in out:
                out[stem + name] = torch.zeros(views * len(LEVELS), like.shape[1], dtype=like.dtype)
    return out
