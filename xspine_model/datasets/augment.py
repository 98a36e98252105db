"""Image augmentation in training: what a real C-arm varies that one simulator setting does not.

Off by default (the study trains without it), set in a run config's
``[augment]`` table. Every augmentation acts on one view's image of
-ln(I/I0) (the stored line integrals, before normalisation), each view drawn
on its own, in this order:

- ``gain`` (lo, hi): a multiplicative gain on the line integral (a denser or
  thinner patient, another kVp); (1, 1) is off;
- ``gamma`` (lo, hi): 16 (x / 16)^g on the line integral over its stored
  range 0-16 (a detector's or a display's response curve); (1, 1) is off;
- ``photons`` (lo, hi): photons per pixel reaching an unattenuated pixel:
  the counts are Poisson(N exp(-x)) and the image -ln(counts / N), log-
  uniform in N (quantum noise of a lower dose); (0, 0) is off;
- ``blur_px`` (lo, hi): a Gaussian blur of that sigma in pixels (focal spot
  and detector unsharpness); (0, 0) is off;
- ``shift_px``: an integer in-plane shift of up to that many pixels in each
  direction, the uncovered border filled with 0 (no attenuation); 0 is off.
  The landmark policy's labels move with the image, and a landmark shifted
  out of the view becomes invisible; ACT's targets (actions) do not depend
  on where a view sits.

Seeded: a sample's augmentation is drawn from its own generator (the
dataset's seed, the epoch and the sample index, then a stream of its own),
so every loader worker and every layout of workers gives the same images,
and turning augmentation on leaves the sampled windows unchanged.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from xspine_data.errors import ConfigError

#: the stored range of -ln(I/I0) (uint16 / 4096: episodes clip there)
MAX_LINE_INTEGRAL = 16.0


@dataclass(frozen=True)
class AugmentConfig:
    """``[augment]``: ranges drawn uniformly per view and sample (``photons`` log-uniformly); see the module."""

    gain: tuple[float, float] = (1.0, 1.0)
    gamma: tuple[float, float] = (1.0, 1.0)
    photons: tuple[float, float] = (0.0, 0.0)
    blur_px: tuple[float, float] = (0.0, 0.0)
    shift_px: int = 0

    def __post_init__(self):
        for name, lo_min in (("gain", 1e-3), ("gamma", 1e-3), ("photons", 0.0), ("blur_px", 0.0)):
            v = getattr(self, name)
            if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(_finite(x) for x in v)):
                raise ConfigError(f"Expected augment {name} = [lo, hi] (two numbers). Got {v!r} instead.")
            lo, hi = float(v[0]), float(v[1])
            if not lo_min <= lo <= hi:
                raise ConfigError(f"Expected {lo_min:g} <= lo <= hi for augment {name}. Got {[lo, hi]} instead.")
            object.__setattr__(self, name, (lo, hi))
        if self.photons != (0.0, 0.0) and self.photons[0] < 1.0:
            raise ConfigError(f"Expected augment photons of at least 1 (or [0, 0]: off). Got {list(self.photons)}.")
        if isinstance(self.shift_px, bool) or not isinstance(self.shift_px, int) or self.shift_px < 0:
            raise ConfigError(f"Expected augment shift_px, a whole number >= 0. Got {self.shift_px!r} instead.")

    @property
    def on(self) -> bool:
        return self != AugmentConfig()

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def augment_view(x: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, int]]:
    """One view's (H, W) line integrals, augmented; and its shift (du, dv) in pixels (columns, rows)."""
    y = np.asarray(x, np.float64)
    if cfg.gain != (1.0, 1.0):
        y = y * rng.uniform(*cfg.gain)
    if cfg.gamma != (1.0, 1.0):
        y = MAX_LINE_INTEGRAL * (np.clip(y, 0.0, None) / MAX_LINE_INTEGRAL) ** rng.uniform(*cfg.gamma)
    if cfg.photons != (0.0, 0.0):
        n = math.exp(rng.uniform(math.log(cfg.photons[0]), math.log(cfg.photons[1])))
        counts = rng.poisson(n * np.exp(-np.clip(y, 0.0, None)))
        y = -np.log(np.maximum(counts, 0.5) / n)  # no photon at all: half a count, as a detector floor
    if cfg.blur_px != (0.0, 0.0):
        sigma = rng.uniform(*cfg.blur_px)
        if sigma > 0:
            y = ndimage.gaussian_filter(y, sigma, mode="nearest")
    du = dv = 0
    if cfg.shift_px:
        du, dv = (int(s) for s in rng.integers(-cfg.shift_px, cfg.shift_px + 1, size=2))
        y = shift(y, du, dv)
    return np.clip(y, 0.0, MAX_LINE_INTEGRAL).astype(np.float32), (du, dv)


def shift(img: np.ndarray, du: int, dv: int) -> np.ndarray:
    """``img`` moved du columns right and dv rows down; the uncovered border is 0."""
    out = np.zeros_like(img)
    h, w = img.shape
    src_r, dst_r = slice(max(0, -dv), min(h, h - dv)), slice(max(0, dv), min(h, h + dv))
    src_c, dst_c = slice(max(0, -du), min(w, w - du)), slice(max(0, du), min(w, w + du))
    out[dst_r, dst_c] = img[src_r, src_c]
    return out


def augment_views(
    images: np.ndarray, cfg: AugmentConfig | None, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """(V, H, W) images, each view augmented on its own; and the (V, 2) shifts (du, dv)."""
    if cfg is None or not cfg.on:
        return images, np.zeros((len(images), 2), np.int64)
    out, shifts = zip(*(augment_view(v, cfg, rng) for v in images), strict=True)
    return np.stack(out), np.array(shifts, np.int64)


def move_labels(
    uv: np.ndarray, visible: np.ndarray, shifts: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Landmark pixels (V, K, 2) (u column, v row) moved with their views' shifts; a landmark moved out
    of its (H, W) view is no longer visible."""
    moved = uv + shifts[:, None, :].astype(uv.dtype)
    h, w = size
    inside = (moved[..., 0] >= 0) & (moved[..., 0] <= w - 1) & (moved[..., 1] >= 0) & (moved[..., 1] <= h - 1)
    return moved, visible & inside
