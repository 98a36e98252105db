"""Image augmentation in training: what a real C-arm varies that one simulator setting does not.

Off by default (the study trains without it), set in a run config's
``[augment]`` table. Every augmentation acts on one view's image of
-ln(I/I0) (the stored line integrals, before normalisation), each view drawn
on its own, in this order. First what lies in the beam (line integrals add
along a ray, so an object in the beam adds its own):

- ``tissue_mm`` (lo, hi): more (or, negative, less) soft tissue in the beam,
  in mm of water (``WATER_MU_PER_MM`` at a C-arm's ~60 keV effective energy),
  thicker by up to ``TISSUE_GRADIENT`` on one side of the view than on the
  other (a patient's habitus); (0, 0) is off;
- ``distractors`` (lo, hi): that many rib-like bones (tubes along circular
  arcs) across each view, a whole number drawn uniformly, of peak line
  integral ``distractor_peak`` (lo, hi) and radius ``distractor_px`` (lo, hi)
  pixels: bones the phantoms do not put where a patient has them; (0, 0) is off;
- ``densities`` (lo, hi): that many large smooth densities in each view, a whole
  number drawn uniformly: the projection of a homogeneous ellipsoid (a
  heart, a contrast-filled vessel, bowel content), peak line integral
  ``density_peak`` (lo, hi) through its centre (negative: less dense than
  what it displaces, as a lung or gas), semi-axes ``density_px`` (lo, hi)
  pixels drawn one by one, at any orientation, its centre anywhere within
  a quarter of the view outside it: what filled a real patient's AP views
  where the phantoms had little (docs/results.md); (0, 0) is off;
- ``bone_contrast`` (lo, hi): the image's detail (its difference from an
  8 px Gaussian background) scaled: denser or thinner bone against the
  tissue round it; (1, 1) is off;
- ``texture`` (lo, hi): multiplicative correlated noise (1.5 px) of that
  spread: another trabecular and soft-tissue texture; (0, 0) is off.

Then what the imaging chain varies:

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

Before both, what the scanner that made the CT varies (``slice_mm``, ``kernel_mm``), added to the
store's own (the cohort's phantoms are written at 0.7 x 0.7 x 2.5 mm, as the chest CT is; real CTs
run from 0.6 to 3 mm slices and from sharp to soft kernels). Blurring the volume and projecting it
is blurring its projection: a line integral of a volume convolved with a kernel perpendicular to
the ray is the projection convolved with the kernel's image (exact for parallel rays; within the
cone's few degrees of divergence for a C-arm). So the scanner is modelled on the stored views, one
scanner per sample (every view of it blurred alike, each at its own magnification):

- ``slice_mm`` (lo, hi): a further slice profile, the FWHM of a Gaussian along the body's axis
  (world +z, superior), in mm; (0, 0) is off;
- ``kernel_mm`` (lo, hi): a further in-plane blur of the reconstruction kernel, FWHM in mm, across
  the ray in the axial plane; (0, 0) is off.

Each becomes a Gaussian of that FWHM in the view, through the view's pixels per mm at the pedicle
(``scanner_axes``, from the episode's projection matrices). CT noise is left out: 10-20 HU per voxel
averages out over the hundreds of voxels a ray crosses, far below the views' quantum noise.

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
from xspine_data.geometry.triangulate import camera_centres

#: the stored range of -ln(I/I0) (uint16 / 4096: episodes clip there)
MAX_LINE_INTEGRAL = 16.0
#: water's linear attenuation at ~60 keV (NIST XCOM: 0.206 /cm), per mm
WATER_MU_PER_MM = 0.0206
#: the largest relative change of the added tissue across a view
TISSUE_GRADIENT = 0.25
_PAIRS = (
    ("gain", 1e-3, (1.0, 1.0)),
    ("gamma", 1e-3, (1.0, 1.0)),
    ("photons", 0.0, (0.0, 0.0)),
    ("blur_px", 0.0, (0.0, 0.0)),
    ("tissue_mm", -200.0, (0.0, 0.0)),
    ("distractors", 0.0, (0.0, 0.0)),
    ("distractor_peak", 0.0, (0.3, 1.2)),
    ("distractor_px", 0.5, (1.5, 4.0)),
    ("densities", 0.0, (0.0, 0.0)),
    ("density_peak", -MAX_LINE_INTEGRAL, (0.2, 1.5)),
    ("density_px", 1.0, (8.0, 60.0)),
    ("bone_contrast", 1e-3, (1.0, 1.0)),
    ("texture", 0.0, (0.0, 0.0)),
    ("slice_mm", 0.0, (0.0, 0.0)),
    ("kernel_mm", 0.0, (0.0, 0.0)),
)
#: a Gaussian's FWHM over its sd, 2 sqrt(2 ln 2)
FWHM_PER_SD = 2.0 * math.sqrt(2.0 * math.log(2.0))


@dataclass(frozen=True)
class AugmentConfig:
    """``[augment]``: ranges drawn uniformly per view and sample (``photons`` log-uniformly); see the module."""

    gain: tuple[float, float] = (1.0, 1.0)
    gamma: tuple[float, float] = (1.0, 1.0)
    photons: tuple[float, float] = (0.0, 0.0)
    blur_px: tuple[float, float] = (0.0, 0.0)
    shift_px: int = 0
    tissue_mm: tuple[float, float] = (0.0, 0.0)
    distractors: tuple[float, float] = (0.0, 0.0)
    distractor_peak: tuple[float, float] = (0.3, 1.2)
    distractor_px: tuple[float, float] = (1.5, 4.0)
    densities: tuple[float, float] = (0.0, 0.0)
    density_peak: tuple[float, float] = (0.2, 1.5)
    density_px: tuple[float, float] = (8.0, 60.0)
    bone_contrast: tuple[float, float] = (1.0, 1.0)
    texture: tuple[float, float] = (0.0, 0.0)
    slice_mm: tuple[float, float] = (0.0, 0.0)
    kernel_mm: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        for name, lo_min, _ in _PAIRS:
            v = getattr(self, name)
            if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(_finite(x) for x in v)):
                raise ConfigError(f"Expected augment {name} = [lo, hi] (two numbers). Got {v!r} instead.")
            lo, hi = float(v[0]), float(v[1])
            if not lo_min <= lo <= hi:
                raise ConfigError(f"Expected {lo_min:g} <= lo <= hi for augment {name}. Got {[lo, hi]} instead.")
            object.__setattr__(self, name, (lo, hi))
        for name in ("distractors", "densities"):
            if any(float(v) != int(v) for v in getattr(self, name)):
                raise ConfigError(
                    f"Expected augment {name} = [lo, hi], whole numbers. Got {list(getattr(self, name))}."
                )
        if self.photons != (0.0, 0.0) and self.photons[0] < 1.0:
            raise ConfigError(f"Expected augment photons of at least 1 (or [0, 0]: off). Got {list(self.photons)}.")
        if isinstance(self.shift_px, bool) or not isinstance(self.shift_px, int) or self.shift_px < 0:
            raise ConfigError(f"Expected augment shift_px, a whole number >= 0. Got {self.shift_px!r} instead.")

    @property
    def on(self) -> bool:
        return self != AugmentConfig()

    @property
    def anatomy_on(self) -> bool:
        return any(getattr(self, n) != off for n, _, off in _PAIRS if n in _ANATOMY)

    def to_dict(self) -> dict:
        """The config as TOML-ready values; keys added after a run was trained are left out while off,
        so that earlier run configs read back equal."""
        out = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        if not self.anatomy_on:
            for name in _ANATOMY + ("distractor_peak", "distractor_px"):
                out.pop(name)
        if self.densities == (0.0, 0.0):
            for name in ("densities", "density_peak", "density_px"):
                out.pop(name, None)
        if not self.scanner_on:
            for name in _SCANNER:
                out.pop(name)
        return out

    @property
    def scanner_on(self) -> bool:
        return any(getattr(self, n) != (0.0, 0.0) for n in _SCANNER)


_ANATOMY = ("tissue_mm", "distractors", "densities", "bone_contrast", "texture")
_SCANNER = ("slice_mm", "kernel_mm")


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def augment_view(x: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, int]]:
    """One view's (H, W) line integrals, augmented; and its shift (du, dv) in pixels (columns, rows)."""
    y = np.asarray(x, np.float64)
    if cfg.anatomy_on:
        y = _anatomy(y, cfg, rng)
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


def _anatomy(y: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """What lies in the beam: tissue, distractor bones, bone contrast, texture (see the module)."""
    h, w = y.shape
    if cfg.tissue_mm != (0.0, 0.0):
        t = rng.uniform(*cfg.tissue_mm) * WATER_MU_PER_MM
        a = rng.uniform(0.0, 2 * np.pi)
        rows, cols = np.mgrid[0:h, 0:w]
        u, v = (2 * cols - (w - 1)) / max(w - 1, 1), (2 * rows - (h - 1)) / max(h - 1, 1)  # -1..1 edge to edge
        ramp = (np.cos(a) * u + np.sin(a) * v) / (abs(np.cos(a)) + abs(np.sin(a)))  # -1..1 at the corners
        y = y + t * (1.0 + TISSUE_GRADIENT * ramp)
    if cfg.distractors != (0.0, 0.0):
        n = int(rng.integers(int(cfg.distractors[0]), int(cfg.distractors[1]) + 1))
        for _ in range(n):
            y = y + rib_like(h, w, rng.uniform(*cfg.distractor_peak), rng.uniform(*cfg.distractor_px), rng)
    if cfg.densities != (0.0, 0.0):
        n = int(rng.integers(int(cfg.densities[0]), int(cfg.densities[1]) + 1))
        for _ in range(n):
            axes = rng.uniform(*cfg.density_px, size=2)
            y = y + ellipsoid_like(h, w, rng.uniform(*cfg.density_peak), axes, rng)
    if cfg.bone_contrast != (1.0, 1.0):
        background = ndimage.gaussian_filter(y, 8.0, mode="nearest")
        y = background + rng.uniform(*cfg.bone_contrast) * (y - background)
    if cfg.texture != (0.0, 0.0):
        noise = ndimage.gaussian_filter(rng.standard_normal((h, w)), 1.5, mode="wrap")
        y = y * (1.0 + rng.uniform(*cfg.texture) * noise / max(float(noise.std()), 1e-9))
    return y


def rib_like(h: int, w: int, peak: float, radius: float, rng: np.random.Generator) -> np.ndarray:
    """(h, w) line integrals of a tube of ``radius`` px and peak ``peak`` (through its axis) along a
    circular arc across the view: peak * sqrt(1 - (d / radius)^2) at a distance d from the arc."""
    mid = rng.uniform([0, 0], [w, h])
    heading = rng.uniform(0.0, 2 * np.pi)
    bend = rng.uniform(0.5, 3.0) * max(h, w)  # the arc's radius
    turn = 1.0 if rng.random() < 0.5 else -1.0
    half = rng.uniform(0.15, 0.6) * max(h, w) / bend  # half the arc's angle
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    tangent = np.array([np.cos(heading), np.sin(heading)])
    normal = turn * np.array([-tangent[1], tangent[0]])
    centre = mid + bend * normal
    du, dv = cols - centre[0], rows - centre[1]
    rel = np.arctan2(du * -normal[1] - dv * -normal[0], du * -normal[0] + dv * -normal[1])  # angle from mid
    on_arc = np.abs(rel) <= half
    d = np.abs(np.hypot(du, dv) - bend)
    ends = [centre + bend * (-normal * np.cos(t) + _perp(-normal) * np.sin(t)) for t in (-half, half)]
    d_end = np.minimum(*(np.hypot(cols - e[0], rows - e[1]) for e in ends))
    d = np.where(on_arc, d, d_end)
    return peak * np.sqrt(np.clip(1.0 - (d / radius) ** 2, 0.0, None))


def ellipsoid_like(h: int, w: int, peak: float, axes: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(h, w) line integrals of a homogeneous ellipsoid seen along one of its axes: peak *
    sqrt(1 - r^2), r the elliptic radius for semi-axes ``axes`` (px) at a random orientation,
    centred anywhere up to a quarter of the view outside it."""
    centre = rng.uniform([-0.25 * w, -0.25 * h], [1.25 * w, 1.25 * h])
    a = rng.uniform(0.0, np.pi)
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    du, dv = cols - centre[0], rows - centre[1]
    r2 = ((np.cos(a) * du + np.sin(a) * dv) / axes[0]) ** 2 + ((-np.sin(a) * du + np.cos(a) * dv) / axes[1]) ** 2
    return peak * np.sqrt(np.clip(1.0 - r2, 0.0, None))


def _perp(v: np.ndarray) -> np.ndarray:
    """v turned +90 degrees in (u, v) pixel axes, matching the angle atan2 measures."""
    return np.array([-v[1], v[0]])


def shift(img: np.ndarray, du: int, dv: int) -> np.ndarray:
    """``img`` moved du columns right and dv rows down; the uncovered border is 0."""
    out = np.zeros_like(img)
    h, w = img.shape
    src_r, dst_r = slice(max(0, -dv), min(h, h - dv)), slice(max(0, dv), min(h, h + dv))
    src_c, dst_c = slice(max(0, -du), min(w, w - du)), slice(max(0, du), min(w, w + du))
    out[dst_r, dst_c] = img[src_r, src_c]
    return out


def augment_views(
    images: np.ndarray, cfg: AugmentConfig | None, rng: np.random.Generator, axes: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(V, H, W) images, each view augmented on its own after the sample's one scanner (``axes``: the
    views' (V, 2, 2) ``scanner_axes``, needed when ``slice_mm`` or ``kernel_mm`` is on); and the
    (V, 2) shifts (du, dv)."""
    if cfg is None or not cfg.on:
        return images, np.zeros((len(images), 2), np.int64)
    if cfg.scanner_on:
        if axes is None:
            raise ConfigError("Expected the views' scanner axes for augment slice_mm / kernel_mm. Got none.")
        sd = np.array([rng.uniform(*cfg.slice_mm), rng.uniform(*cfg.kernel_mm)]) / FWHM_PER_SD
        images = np.stack([scanner_blur(v, a, sd) for v, a in zip(images, axes, strict=True)])
    out, shifts = zip(*(augment_view(v, cfg, rng) for v in images), strict=True)
    return np.stack(out), np.array(shifts, np.int64)


def scanner_axes(projections: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(V, 2, 2): for each view's (3, 4) projection, the pixel displacement (du, dv) of 1 mm at world
    ``point`` along the body's axis (world +z, superior) and along the axial-plane direction across
    the view's ray through it (the CT's in-plane blur seen side-on)."""
    P = np.asarray(projections, np.float64)
    x = np.asarray(point, np.float64)
    superior = np.array([0.0, 0.0, 1.0])
    across = np.cross(superior, x - camera_centres(P))  # (V, 3): across each view's ray, in the axial plane
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    pts = np.stack([np.broadcast_to(x, across.shape), x + np.broadcast_to(superior, across.shape), x + across], 1)
    h = np.einsum("vij,vpj->vpi", P, np.concatenate([pts, np.ones(pts.shape[:2] + (1,))], -1))
    uv = h[..., :2] / h[..., 2:]
    return uv[:, 1:] - uv[:, :1]


def scanner_blur(x: np.ndarray, axes: np.ndarray, sd_mm: np.ndarray) -> np.ndarray:
    """One view blurred by a Gaussian of sd ``sd_mm`` (2,) mm along each of its ``axes`` (2, 2) (pixels
    per mm): covariance sum_k sd_k^2 a_k a_k^T in pixels, plus a pixel's own 1/12 px^2 (the Gaussian
    integrated over the pixel), so that a blur along a tilted axis is sampled without aliasing."""
    cov = sum(s**2 * np.outer(a, a) for s, a in zip(sd_mm, axes, strict=True)) + np.eye(2) / 12.0
    r = int(math.ceil(4.0 * math.sqrt(float(np.linalg.eigvalsh(cov)[-1]))))  # 4 sd: 0.1 % of the variance cut
    du, dv = np.meshgrid(np.arange(-r, r + 1.0), np.arange(-r, r + 1.0))
    d = np.stack([du, dv], -1)
    k = np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, np.linalg.inv(cov), d))
    return ndimage.convolve(np.asarray(x, np.float64), k / k.sum(), mode="nearest")


def move_labels(
    uv: np.ndarray, visible: np.ndarray, shifts: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Landmark pixels (V, K, 2) (u column, v row) moved with their views' shifts; a landmark moved out
    of its (H, W) view is no longer visible."""
    moved = uv + shifts[:, None, :].astype(uv.dtype)
    h, w = size
    inside = (moved[..., 0] >= 0) & (moved[..., 0] <= w - 1) & (moved[..., 1] >= 0) & (moved[..., 1] <= h - 1)
    return moved, visible & inside
