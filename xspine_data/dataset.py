"""Reading episodes back, without torch: lazy episodes and training windows.

    from xspine_data.dataset import Episodes
    eps = Episodes("xspine-store", split="train")
    ep = eps.open(eps.ids[0])            # lazy: nothing but attrs read yet
    img = ep.images_at(17)               # (V, H, W) float32 -ln(I/I0), one chunk read
    acts, mask = ep.window(17, 20)       # actions 17..36, zero-padded past the end, mask True where real
    sample = eps.sample(rng, horizon=20) # a random (episode, t) window

Images are stored as uint16 (``sim.quantise.IMAGE_SCALE`` units per unit
of -ln(I/I0)) in chunks of 16 steps, so a window decodes one chunk (2 ms at
256 px), never a whole episode. Actions, poses and
phases are small and read once per opened episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .errors import InputError, NotFoundError, closest
from .sim.quantise import dequantise
from .store import Store

LANDMARKS: tuple[str, ...] = ("tip", "shaft", "entry", "target")


class Episode:
    """One episode store, opened lazily."""

    def __init__(self, store: Store, key: str, episode_id: str = ""):
        self.store, self.key = store, key
        self._group = store.open_object("episodes", key)
        self.attrs = dict(self._group.attrs)
        self.id = episode_id or self.attrs.get("episode", key)
        self.views: list[str] = list(self.attrs["views"])
        self.scale = float(self.attrs["image_scale"])
        self._images = self._group["images"]
        self.steps = int(self._images.shape[0])

    @cached_property
    def actions(self) -> np.ndarray:
        """(T, 11) float64."""
        return np.asarray(self._group["actions"][...])

    @cached_property
    def poses(self) -> np.ndarray:
        """(T, 4, 4) float64 cannula -> world RAS+ mm."""
        return np.asarray(self._group["poses"][...])

    @cached_property
    def phase(self) -> np.ndarray:
        return np.asarray(self._group["phase"][...])

    @cached_property
    def projections(self) -> np.ndarray:
        """(V, 3, 4) world mm -> homogeneous pixels."""
        return np.asarray(self._group["projections"][...])

    @property
    def intrinsics(self) -> np.ndarray:
        """(V, 3, 3) K per view (pixels)."""
        return np.asarray(self._group["intrinsics"][...])

    def images_at(self, t: int) -> np.ndarray:
        """(V, H, W) float32 -ln(I/I0) at step t."""
        if not 0 <= t < self.steps:
            raise IndexError(f"Expected a step in 0-{self.steps - 1} of episode {self.id}. Got {t} instead.")
        return dequantise(self._images[t], self.scale)

    def images(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """(n, V, H, W) float32 for steps start..stop-1."""
        return dequantise(self._images[start:stop], self.scale)

    def window(self, t: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Actions t..t+horizon-1 (horizon, 11), zero past the end, and the mask of real steps."""
        acts = np.zeros((horizon, self.actions.shape[1]))
        n = max(0, min(horizon, self.steps - t))
        acts[:n] = self.actions[t : t + n]
        mask = np.arange(horizon) < n
        return acts, mask

    def project(self, points: np.ndarray) -> np.ndarray:
        """(V, n, 2) pixels (u, v) of world points (n, 3) in every view."""
        h = np.c_[points, np.ones(len(points))] @ self.projections.transpose(0, 2, 1)  # (V, n, 3)
        return h[..., :2] / h[..., 2:3]

    def landmark_points(self, t: int, shaft_mm: float) -> np.ndarray:
        """(4, 3) world RAS+ mm at step t, in ``LANDMARKS`` order: the cannula tip, the
        shaft point ``shaft_mm`` behind it, and the episode's planned entry and target."""
        pose = self.poses[t]
        tip = pose[:3, 3]
        return np.stack(
            [
                tip,
                tip - shaft_mm * pose[:3, 2],
                np.asarray(self.attrs["entry_mm"], float),
                np.asarray(self.attrs["target_mm"], float),
            ]
        )

    def landmarks(self, t: int, shaft_mm: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
        """Landmark labels at step t from the stored poses, plan and projection matrices
        (no simulation): (V, 4, 2) float64 pixels (u, v) per view and ``LANDMARKS``
        entry, and (V, 4) bool visible: in front of the source and inside the image
        (pixel centres run 0..W-1, so the image spans -0.5..W-0.5)."""
        pts = self.landmark_points(t, shaft_mm)
        h = np.c_[pts, np.ones(len(pts))] @ self.projections.transpose(0, 2, 1)  # (V, 4, 3)
        depth = h[..., 2]
        uv = h[..., :2] / np.where(np.abs(depth) < 1e-9, 1e-9, depth)[..., None]
        height, width = self._images.shape[-2:]
        inside = (uv[..., 0] >= -0.5) & (uv[..., 0] < width - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < height - 0.5)
        return uv, inside & (depth > 0)


@dataclass(frozen=True)
class Sample:
    episode: str
    t: int
    images: np.ndarray  # (V, H, W) float32
    actions: np.ndarray  # (horizon, 11)
    mask: np.ndarray  # (horizon,) bool
    side: int


class Episodes:
    """The episodes of a store (optionally one split), from ``episodes.parquet``."""

    def __init__(self, store: Store | str, split: str | None = None, cache: int = 16):
        self.store = store if isinstance(store, Store) else Store(store)
        table = self.store.read_table("episodes")
        if table is None:
            raise InputError(
                "no episodes table (build the episodes stage first)", file=self.store.table_path("episodes")
            )
        rows = [r for r in table.to_pylist() if split is None or r["split"] == split]
        self.rows = {r["episode"]: r for r in rows}
        self.ids = sorted(self.rows)
        self._open: dict[str, Episode] = {}
        self._cache = cache

    def __len__(self) -> int:
        return len(self.ids)

    def open(self, episode_id: str) -> Episode:
        if episode_id not in self.rows:
            raise NotFoundError(
                f"Expected an episode id of this store (e.g. {self.ids[0] if self.ids else 'none built'}). "
                f"Got {episode_id!r} instead.{closest(episode_id, self.ids)}"
            )
        ep = self._open.pop(episode_id, None) or Episode(self.store, self.rows[episode_id]["key"], episode_id)
        self._open[episode_id] = ep  # most recently used last
        while len(self._open) > self._cache:
            self._open.pop(next(iter(self._open)))
        return ep

    def sample(self, rng: np.random.Generator, horizon: int) -> Sample:
        """A uniformly random (episode, step) window."""
        eid = self.ids[int(rng.integers(len(self.ids)))]
        ep = self.open(eid)
        t = int(rng.integers(ep.steps))
        acts, mask = ep.window(t, horizon)
        return Sample(eid, t, ep.images_at(t), acts, mask, int(ep.actions[0, 10]))


def open_episode(store: Store | str, episode_id: str) -> Episode:
    """An episode by id (subject/level/side/repeat)."""
    return Episodes(store).open(episode_id)
