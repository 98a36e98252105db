"""One episode's set-up and its expert: what episode synthesis, rollout and evaluation share.

Every episode, stored or rolled out, is drawn the same way from one
generator: the C-arm's view offsets first, then the cannula's start
(``draw_start``); its scene is the vertebra's four views with those offsets
(``episode_scene``); the expert moves from the start to the plan in the
three phases (``expert_motion``: navigation to the entry, orientation onto
the planned axis, insertion to the target), encoded as the 11-D actions
that episodes store (``expert_actions``). A reference policy gets the same
expert from any pose, which is what makes corrections cheap.

All points and vectors are world RAS+ mm.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from .config import EpisodeParams, SimParams
from .motion import (
    INSERTION,
    center_initial_pose,
    encode_actions,
    expert_poses,
    frame,
    phase_steps,
    random_initial_pose,
)
from .scenes import VertebraFrame, cameras, load_volume, photons_per_view
from .sim.carm import random_offsets
from .sim.projector import Volume
from .sim.scene import Scene


@dataclass(frozen=True)
class Target:
    """A planned trajectory: entry and target, and the vertebra frame's right axis, isocentre and AP beam."""

    trajectory: str
    side: str
    entry: np.ndarray
    target: np.ndarray
    right: np.ndarray  # vertebra frame x axis
    isocentre: np.ndarray
    ap_beam: np.ndarray

    @property
    def axis(self) -> np.ndarray:
        d = self.target - self.entry
        return d / np.linalg.norm(d)

    @property
    def final_pose(self) -> np.ndarray:
        """(4, 4) cannula -> world with the tip at the target on the planned axis."""
        return frame(self.target, self.axis, self.right)

    @classmethod
    def of(cls, row: dict, vf: VertebraFrame) -> Target:
        """From a ``trajectories`` row and its vertebra's frame."""
        entry, target = np.asarray(row["entry_mm"], float), np.asarray(row["target_mm"], float)
        return cls(row["trajectory"], row["side"], entry, target, vf.right, vf.isocentre, vf.ap_beam)


@dataclass(frozen=True)
class Start:
    """Where an episode begins: the C-arm's view offsets and the cannula's pose, and how far that pose
    is from the plan (tip to entry in mm, shaft to planned axis in degrees)."""

    offsets: dict
    pose: np.ndarray
    distance_mm: float
    angle_deg: float


def draw_start(rng: np.random.Generator, tgt: Target, sim: SimParams, ep: EpisodeParams, init: str) -> Start:
    """View offsets, then the start pose (``init``: random | center), from ``rng`` in that order."""
    offsets = random_offsets(rng, sim.carm)
    if init == "center":
        pose = center_initial_pose(tgt.isocentre, tgt.ap_beam, tgt.right, ep.center_distance_mm)
        dist = float(np.linalg.norm(pose[:3, 3] - tgt.entry))
        angle = float(np.rad2deg(np.arccos(np.clip(pose[:3, 2] @ tgt.axis, -1.0, 1.0))))
        return Start(offsets, pose, dist, angle)
    pose, dist, angle = random_initial_pose(
        rng,
        tgt.entry,
        tgt.axis,
        tgt.right,
        (ep.init_distance_min_mm, ep.init_distance_max_mm),
        (ep.init_angle_min_deg, ep.init_angle_max_deg),
        ep.init_cone_deg,
    )
    return Start(offsets, pose, dist, angle)


@dataclass(frozen=True)
class ExpertMotion:
    """The expert's T poses from a start, their phases, the steps per phase and the final pose."""

    poses: np.ndarray  # (T, 4, 4)
    phase: np.ndarray  # (T,) 0 navigation, 1 orientation, 2 insertion
    counts: tuple[int, int, int]
    final: np.ndarray  # (4, 4)


def expert_motion(start: np.ndarray, tgt: Target, ep: EpisodeParams) -> ExpertMotion:
    """The expert from the pose ``start`` to the plan, in ``ep.steps`` steps split over the phases
    in proportion to their lengths (``motion.phase_steps``)."""
    final = tgt.final_pose
    pivot = float(np.arccos(np.clip(start[:3, 2] @ tgt.axis, -1.0, 1.0)))
    counts = phase_steps(
        float(np.linalg.norm(tgt.entry - start[:3, 3])),
        pivot,
        float(np.linalg.norm(tgt.target - tgt.entry)),
        ep.steps,
        ep.min_phase_steps,
        ep.mm_per_rad,
    )
    poses, phase = expert_poses(start, tgt.entry, final, counts, profile=ep.profile)
    return ExpertMotion(poses, phase, tuple(counts), final)


def expert_actions(start: np.ndarray, tgt: Target, ep: EpisodeParams) -> np.ndarray:
    """(T, 11) the expert's actions from the pose ``start`` to the plan (``motion.ACTION_NAMES``)."""
    m = expert_motion(start, tgt, ep)
    return encode_actions(m.poses, m.phase, tgt.side)


def path_mm(pose: np.ndarray, tgt: Target, ep: EpisodeParams) -> float:
    """The expert's path from ``pose`` to the target: tip to entry, pivot onto the planned axis
    (``ep.mm_per_rad`` mm per radian, as ``motion.phase_steps`` weighs it) and the insertion."""
    pivot = float(np.arccos(np.clip(pose[:3, 2] @ tgt.axis, -1.0, 1.0)))
    nav = float(np.linalg.norm(tgt.entry - pose[:3, 3]))
    return nav + pivot * ep.mm_per_rad + float(np.linalg.norm(tgt.target - tgt.entry))


#: a pose within these of the planned axis, past the entry, is inserting: the expert goes on inserting
ON_AXIS_MM, ON_AXIS_DEG = 0.5, 0.5


def corrective_actions(pose: np.ndarray, tgt: Target, ep: EpisodeParams, pace_mm: float) -> np.ndarray:
    """(n, 11) the expert's actions from any pose (the label of a correction, DAgger), at
    ``pace_mm`` of ``path_mm`` per move (a rollout keeps the pace its start gave the expert:
    ``path_mm(start) / (ep.steps - 1)``); the last action is the stop.

    The expert is taken as under way, not starting from rest (a label that starts from rest
    would teach a policy to creep at every step): the phases left to do are those with work
    left (more than 0.1 mm or 0.1 deg), the first of them at constant speed, the later ones as
    in episodes (``ep.profile``, at least ``ep.min_phase_steps`` moves). A pose on the planned
    axis past the entry (within ``ON_AXIS_MM`` and ``ON_AXIS_DEG``) goes on inserting, straight
    to the target, its small tilt and offset taken out in the first move; a tip that entered the
    bone off the plan is taken back to the entry first."""
    tip, z, axis = pose[:3, 3], pose[:3, 2], tgt.axis
    length = float(np.linalg.norm(tgt.target - tgt.entry))
    depth = float((tip - tgt.entry) @ axis)
    off = float(np.linalg.norm((tip - tgt.entry) - depth * axis))
    angle = math.acos(float(np.clip(z @ axis, -1.0, 1.0)))
    if off <= ON_AXIS_MM and math.degrees(angle) <= ON_AXIS_DEG and depth >= 0.0:
        moves = max(0, math.ceil(float(np.linalg.norm(tgt.target - tip)) / pace_mm - 1e-9))
        poses = np.repeat(pose[None], moves + 1, axis=0)
        final = tgt.final_pose
        for k in range(1, moves + 1):  # the residual tilt and offset taken out on the way
            poses[k, :3, :3] = final[:3, :3]
            poses[k, :3, 3] = tip + (k / moves) * (tgt.target - tip)
        return encode_actions(poses, np.full(moves + 1, INSERTION), tgt.side)
    work = (
        float(np.linalg.norm(tgt.entry - tip)) if np.linalg.norm(tgt.entry - tip) > 0.1 else 0.0,
        angle * ep.mm_per_rad if math.degrees(angle) > 0.1 else 0.0,
        length,
    )
    first = next(i for i, w in enumerate(work) if w > 0)
    counts = tuple(
        0 if w == 0 else max(1 if i == first else ep.min_phase_steps, math.ceil(w / pace_mm - 1e-9))
        for i, w in enumerate(work)
    )
    poses, phase = expert_poses(pose, tgt.entry, tgt.final_pose, counts, first_linear=True, profile=ep.profile)
    return encode_actions(poses, phase, tgt.side)


def episode_scene(
    vf: VertebraFrame, volume: Volume, sim: SimParams, views: tuple[str, ...], offsets: dict | None
) -> Scene:
    """The views of a vertebra with an episode's view offsets: anatomy projected once, the cannula per frame."""
    cams = cameras(vf, sim, offsets, views)
    return Scene(volume, cams, sim.spectrum(), sim.cannula, step_mm=sim.step_mm, photons=photons_per_view(cams, sim))


class Volumes:
    """Subjects' ray-kernel volumes, one subject at a time (about 0.5 GiB for a real CT).

    Thread-safe: a Dask worker may run several episode tasks on threads of one process."""

    def __init__(self):
        self._lock = threading.Lock()
        self._key: str | None = None
        self._volume: Volume | None = None

    def get(self, store, subject: str, import_key: str) -> Volume:
        with self._lock:
            if self._key != import_key:
                self._volume, self._key = None, None  # free the last one before laying out the next
                self._volume, self._key = load_volume(store, subject, import_key), import_key
            return self._volume
