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

Correction episodes (DAgger, the ``corrections`` stage of ``xspine_model``)
have the same layout; their poses are where a policy went, and at each of
them the expert's corrective chunk (``chunks``) is the label. Ask for them
with ``corrections=``: the policy digests whose corrections join the split
(only those of subjects the split holds now)::

    eps = Episodes("xspine-store", split="train", corrections=["3f9c..."])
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

    def __init__(self, store: Store, key: str, episode_id: str = "", stage: str = "episodes"):
        self.store, self.key, self.stage = store, key, stage
        self._group = store.open_object(stage, key)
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
    def executed(self) -> np.ndarray:
        """(T, 11) float64 the action taken from each frame: a correction episode's executed
        actions (zero where it stopped), an expert episode's own."""
        if "executed" in self._group:
            return np.asarray(self._group["executed"][...])
        return self.actions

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

    @property
    def image_shape(self) -> tuple[int, int]:
        """(H, W) of every view's images."""
        return tuple(int(n) for n in self._images.shape[-2:])

    def stored_images(self) -> np.ndarray:
        """(T, V, H, W) uint16 as stored (``image_scale`` units per unit of -ln(I/I0))."""
        return np.asarray(self._images[...])

    def images(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """(n, V, H, W) float32 for steps start..stop-1."""
        return dequantise(self._images[start:stop], self.scale)

    @cached_property
    def chunks(self) -> tuple[np.ndarray, np.ndarray] | None:
        """A correction episode's labels: (T, H, 11) the expert's chunk from each visited pose and
        (T,) its real steps; None for an expert episode (its own actions are the chunk)."""
        if "chunks" not in self._group:
            return None
        return np.asarray(self._group["chunks"][...]), np.asarray(self._group["chunk_steps"][...])

    def window(self, t: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """Actions t..t+horizon-1 (horizon, 11), zero past the end, and the mask of real steps.
        For a correction episode: the expert's chunk from the pose at t (zero past its end)."""
        acts = np.zeros((horizon, self.actions.shape[1]))
        if self.chunks is not None:
            chunks, steps = self.chunks
            n = max(0, min(horizon, int(steps[t]), chunks.shape[1]))
            acts[:n] = chunks[t, :n]
            return acts, np.arange(horizon) < n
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
    """The episodes of a store (optionally one split), from ``episodes.parquet``, and with
    ``corrections`` (policy digests) those policies' correction episodes of the same subjects,
    from ``corrections.parquet`` (their rows carry ``stage = "corrections"``)."""

    def __init__(
        self, store: Store | str, split: str | None = None, cache: int = 16, corrections: list[str] | None = None
    ):
        self.store = store if isinstance(store, Store) else Store(store)
        table = self.store.read_table("episodes")
        if table is None:
            raise InputError(
                "no episodes table (build the episodes stage first)", file=self.store.table_path("episodes")
            )
        rows = [dict(r, stage="episodes") for r in table.to_pylist() if split is None or r["split"] == split]
        if corrections:
            rows += self._corrections(set(corrections), {r["subject"] for r in rows})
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
        row = self.rows[episode_id]
        ep = self._open.pop(episode_id, None) or Episode(self.store, row["key"], episode_id, row["stage"])
        self._open[episode_id] = ep  # most recently used last
        while len(self._open) > self._cache:
            self._open.pop(next(iter(self._open)))
        return ep

    def _corrections(self, digests: set[str], subjects: set[str]) -> list[dict]:
        """Rows of the correction episodes of policies ``digests`` on ``subjects``: every digest
        must have some (a digest without any is a typo or a round never built)."""
        table = self.store.read_table("corrections")
        rows = [r for r in (table.to_pylist() if table is not None else []) if r["policy_digest"] in digests]
        missing = sorted(digests - {r["policy_digest"] for r in rows})
        if missing:
            raise NotFoundError(
                f"Expected corrections of every policy asked for. Got none of {[d[:12] for d in missing]} "
                f"in {self.store.table_path('corrections')} (build them with xspine-model corrections)"
            )
        return [dict(r, stage="corrections") for r in rows if r["subject"] in subjects]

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
