"""A frozen landmark backbone's outputs on every frame of the episodes ACT trains on.

With the recipe's memory a training window at step t needs the detector's read-out of
every frame 0..t of its episode (``policies.act.memory``), which the detector cannot give per
window on two cores (80 frames x 4 views a window). A frozen detector with no augmentation is a
fixed function of the frame, so it is run once per frame before training and its outputs kept:

    <the backbone run>/checkpoints/act-cache/<episode key>.npz
        features  (T, V, C, h, w) float32  the bottleneck, pooled to the image tokens' 1/32
        uv        (T, V, K, 2) float32     the landmarks' sub-pixel positions (the level prior applied)
        vis       (T, V, K) float32        visibility probabilities
        spread    (T, V, K) float32        heatmap spreads, px
        sha256, views, size                the detector checkpoint, its views (all of the run's, so any
                                           view subset of ACT reads the same file), the image (H, W)

An episode's key is the digest of its content, so a rebuilt episode gets a new file; a file whose
detector digest is not this backbone's is rebuilt. Each file is written whole (a temporary file
renamed), so a killed build leaves no half file and resumes where it stopped. Windows then read
these arrays and never the images, and a step runs without the detector: on 2 cores, 16 windows
of act-memory.toml's model took 0.27 s a step from the cache against 0.33 s from the images, whose
reads (about 15 ms a window) came on top. Building it costs the detector once per stored frame:
on the v7 cohort's 684 train episodes (54,720 frames of 4 views) and the 99 the val windows
draw, 13 min on 2 cores (1.0 s an episode, its read and write included; 2026-12-24). Any later
ACT run on the same backbone and store reuses it.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from xspine_data.anatomy.levels import procedure_index
from xspine_data.dataset import Episodes
from xspine_data.errors import InputError

from ..landmarks.config import TIP
from .backbone import LandmarkBackbone, checkpoint_path
from .memory import frame_estimates, running
from .sightings import mask

# Frames a detector batch (4 views each). On 2 cores the v7 cohort's 80-frame episodes took 0.74 s
# each in batches of 8 against 1.27 s in batches of 32, whose activations outgrow the CPU's caches;
# batches of 4, 8, 16 and 32 gave the same arrays bit for bit there (benchmarks/bench_cache.py).
_FRAMES = 8


def folder(info: dict) -> Path:
    """Where the cache of the backbone that ``Stats.backbone`` records lives."""
    return checkpoint_path(info["checkpoint"]).parent / "act-cache"


def _detector(backbone: LandmarkBackbone, info: dict) -> LandmarkBackbone:
    """The same detector on all of its run's views (ACT's own may be fewer). Built without a draw
    from torch's global generator (its fresh layers' initialisation, overwritten at once): a run
    that builds its cache then trains exactly as a run that found it built."""
    with torch.random.fork_rng(devices=[]):
        full = LandmarkBackbone(info, tuple(info["model"]["views"]))
    full.detector.load_state_dict(backbone.detector.state_dict())
    return full.eval()


@torch.no_grad()
def encode(
    detector: LandmarkBackbone, images: np.ndarray, side: int, stats, level: str | None = None, frames: int = _FRAMES
) -> dict:
    """images (T, V, H, W) of the detector's views, -ln(I/I0), of the treated ``level`` -> the cache's
    arrays of one episode, run ``frames`` frames a batch (``benchmarks/bench_cache.py``)."""
    out = {"features": [], "uv": [], "vis": [], "spread": []}
    for s in range(0, len(images), frames):
        x = torch.from_numpy(stats.normalise_images(images[s : s + frames]))
        lv = None if level is None else torch.full((len(x),), procedure_index(level), dtype=torch.long)
        raw, uv, vis, spr = detector(x, torch.full((len(x),), side, dtype=torch.long), lv)
        pooled = torch.nn.functional.avg_pool2d(raw.flatten(0, 1), 2).unflatten(0, raw.shape[:2])
        for k, v in zip(out, (pooled, uv, vis, spr), strict=True):
            out[k].append(v.float().numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def build(backbone: LandmarkBackbone, stats, eps: Episodes, ids: list[str], progress: bool = True) -> Path:
    """Cache the detector's outputs on the episodes ``ids`` of ``eps`` (expert or corrections) whose
    files are missing or stale; returns the folder."""
    info = stats.backbone
    root = folder(info)
    root.mkdir(parents=True, exist_ok=True)
    views = tuple(info["model"]["views"])
    detector = None
    todo = [i for i in ids if not _fresh(root / f"{eps.rows[i]['key']}.npz", info["sha256"])]
    started = time.perf_counter()
    for n, eid in enumerate(todo):
        if detector is None:
            detector = _detector(backbone, info)
        ep = eps.open(eid)
        missing = [v for v in views if v not in ep.views]
        if missing:
            raise InputError(f"episode {eid} has no view(s) {missing} for the backbone's cache", file=str(root))
        sel = [ep.views.index(v) for v in views]
        images = ep.images()[:, sel]
        arrays = encode(detector, images, int(ep.actions[0, 10]), stats, str(ep.attrs["level"]))
        path = root / f"{eps.rows[eid]['key']}.npz"
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, **arrays, sha256=info["sha256"], views=np.array(views), size=np.array(images.shape[-2:]))
        os.replace(tmp, path)
        if progress and (n + 1) % 50 == 0:
            rate = (time.perf_counter() - started) / (n + 1)
            print(f"backbone cache: {n + 1}/{len(todo)} episodes, {rate:.1f} s each", flush=True)
    return root


def _fresh(path: Path, sha: str) -> bool:
    if not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as f:
            return str(f["sha256"]) == sha
    except (OSError, ValueError, KeyError):
        return False  # damaged: rebuilt


class Reader:
    """An episode's cached arrays for ACT's views, read on first use and kept (in each data-loader
    worker: it holds paths only until then, so it travels to spawned workers). ``memory``: also
    the running entry and target (``memory.running``) through the episode's matrices;
    ``ghosts``: the motion check's visibility threshold (``sightings.mask``, the recipe's motion
    check), whose ghost tips get visibility 0; None leaves the visibilities as cached."""

    def __init__(
        self,
        root: Path,
        keys: dict[str, str],
        views: tuple[str, ...],
        sha: str,
        memory: bool,
        ghosts: float | None = None,
    ):
        self.root, self.keys, self.views, self.sha, self.memory = root, keys, tuple(views), sha, memory
        self.ghosts = ghosts
        self._open: dict[str, dict] = {}

    def get(self, eid: str, projections: np.ndarray, executed: np.ndarray | None = None) -> dict:
        """The arrays of episode ``eid`` whose ACT views have matrices ``projections`` (V, 3, 4);
        ``executed`` (T, 11): the actions taken from its frames (for ``ghosts``)."""
        if eid not in self._open:
            path = self.root / f"{self.keys[eid]}.npz"
            try:
                with np.load(path, allow_pickle=False) as f:
                    if str(f["sha256"]) != self.sha:
                        raise InputError(
                            f"episode {eid}: cached by another backbone; rebuild the cache", file=str(path)
                        )
                    sel = [list(f["views"]).index(v) for v in self.views]
                    arrays = {k: f[k][:, sel] for k in ("features", "uv", "vis", "spread")}
                    arrays["size"] = f["size"].astype(np.int64)
            except (OSError, ValueError, KeyError) as e:
                raise InputError(f"episode {eid}: unreadable backbone cache ({e})", file=str(path)) from None
            if self.ghosts is not None:
                if executed is None:
                    raise ValueError("Expected the episode's executed actions for the motion check. Got none.")
                ghost = mask(arrays["uv"][:, :, TIP], arrays["vis"][:, :, TIP], executed, self.ghosts)
                arrays["vis"][:, :, TIP][ghost] = 0.0
            if self.memory:
                uv, vis = torch.from_numpy(arrays["uv"]), torch.from_numpy(arrays["vis"])
                P = torch.from_numpy(np.asarray(projections, np.float64)).expand(len(uv), -1, -1, -1)
                arrays["memory"] = running(*frame_estimates(uv, vis, P)).numpy()
            self._open[eid] = arrays
        return self._open[eid]
