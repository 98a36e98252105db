"""Expert cannula motion and the study's 11-D actions.

Frames and units: poses are (4, 4) cannula -> world RAS+ mm (docs/episodes.md:
origin at the tip, +z along the shaft in the insertion direction).

Motion (one episode, T poses): from an initial pose near the vertebra,

1. navigation: the tip moves in a straight line to the planned entry, the
   orientation fixed;
2. orientation: the cannula pivots about its tip (the geodesic rotation)
   onto the planned axis;
3. insertion: the tip advances along the axis to the planned target.

The T - 1 moves are shared among the phases in proportion to their path
(mm, and rad x ``mm_per_rad`` for the pivot), each phase getting at least
``min_steps``; within a phase progress follows the minimum-jerk profile
s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 (zero velocity and acceleration at
both ends), or with the profile ``constant`` s(tau) = tau (every move of a
phase the same: a label one frame can tell, since it does not depend on the
time within the phase). ``poses[T - 1]`` is the planned final pose (tip at the target).

Actions (as in the study), one per pose; action t moves ``poses[t]`` to
``poses[t + 1]`` and the last one is a stop (no motion):

    [dp (3) mm, dw (3) rad, dd (1) mm, phase one-hot (3), side (1)]

dp and dw are the translation and rotation vector of the increment in the
cannula's current frame (P_{t+1} = P_t T(dp + dd e_z) R(dw): translate,
then rotate about the new tip); dd is the insertion along the shaft,
used in the insertion phase only (elsewhere 0, and dp carries all of the
translation). Phase one-hot: navigation, orientation, insertion. Side:
0 left, 1 right.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

PHASES: tuple[str, ...] = ("navigation", "orientation", "insertion")
NAVIGATION, ORIENTATION, INSERTION = 0, 1, 2
SIDES = ("left", "right")
ACTION_DIM = 11
ACTION_NAMES = ("dp_x", "dp_y", "dp_z", "dw_x", "dw_y", "dw_z", "dd", "navigation", "orientation", "insertion", "side")


def frame(tip: np.ndarray, axis: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(4, 4) pose with the tip at ``tip``, +z along ``axis``, +x as close to ``right`` as is orthogonal."""
    z = axis / np.linalg.norm(axis)
    x = right - (right @ z) * z
    if np.linalg.norm(x) < 1e-6:  # axis along ``right``: any orthogonal x
        x = np.cross(z, [0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = tip
    return pose


def min_jerk(tau: np.ndarray) -> np.ndarray:
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def phase_steps(
    nav_mm: float, pivot_rad: float, insert_mm: float, steps: int, min_steps: int, mm_per_rad: float
) -> tuple[int, int, int]:
    """Moves per phase summing to ``steps - 1`` (largest remainder over the minimum)."""
    moves = steps - 1
    spare = moves - 3 * min_steps
    if spare < 0:
        raise ValueError(f"Expected steps >= 3 x min_steps + 1 = {3 * min_steps + 1}. Got {steps} instead.")
    w = np.array([nav_mm, pivot_rad * mm_per_rad, insert_mm], float)
    share = spare * w / w.sum() if w.sum() > 0 else np.full(3, spare / 3)
    n = np.floor(share).astype(int)
    for i in np.argsort(-(share - n), kind="stable")[: spare - n.sum()]:
        n[i] += 1
    return tuple(int(k) + min_steps for k in n)


PROFILES = ("min-jerk", "constant")  # progress within a phase (``EpisodeParams.profile``)


def expert_poses(
    initial: np.ndarray,
    entry: np.ndarray,
    final: np.ndarray,
    counts: tuple[int, int, int],
    first_linear: bool = False,
    profile: str = "min-jerk",
) -> tuple[np.ndarray, np.ndarray]:
    """(T, 4, 4) poses and (T,) phase codes of the three phases (T = sum(counts) + 1), each a
    minimum-jerk profile from rest to rest, or at constant speed with ``profile = "constant"``;
    with ``first_linear`` the first phase that moves goes at constant speed either way (a motion
    already under way: corrections)."""
    if profile not in PROFILES:
        raise ValueError(f"Expected a motion profile in {PROFILES}. Got {profile!r} instead.")
    n_nav, n_or, n_ins = counts
    first = next((i for i, n in enumerate(counts) if n), -1) if first_linear else -1
    constant = profile == "constant"

    def profile_at(i: int, k: int, n: int) -> float:
        return k / n if constant or i == first else min_jerk(k / n)

    poses, phase = [], []
    p0, r0 = initial[:3, 3], initial[:3, :3]
    for k in range(n_nav):
        s = profile_at(0, k, n_nav)
        poses.append(_pose(r0, p0 + s * (entry - p0)))
        phase.append(NAVIGATION)
    pivot = Rotation.from_matrix(r0.T @ final[:3, :3]).as_rotvec()  # in the cannula frame
    for k in range(n_or):
        s = profile_at(1, k, n_or)
        poses.append(_pose(r0 @ Rotation.from_rotvec(s * pivot).as_matrix(), entry))
        phase.append(ORIENTATION)
    target = final[:3, 3]
    for k in range(n_ins):
        s = profile_at(2, k, n_ins)
        poses.append(_pose(final[:3, :3], entry + s * (target - entry)))
        phase.append(INSERTION)
    poses.append(final.copy())
    phase.append(INSERTION)
    return np.stack(poses), np.array(phase, np.uint8)


def _pose(rot: np.ndarray, tip: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, tip
    return m


def encode_actions(poses: np.ndarray, phase: np.ndarray, side: str) -> np.ndarray:
    """(T, 11) float64 actions taking each pose to the next; the last is a stop."""
    t = len(poses)
    out = np.zeros((t, ACTION_DIM))
    for k in range(t - 1):
        delta = np.linalg.inv(poses[k]) @ poses[k + 1]
        v = delta[:3, 3]
        dd = v[2] if phase[k] == INSERTION else 0.0
        out[k, 0:3] = v - [0.0, 0.0, dd]
        out[k, 3:6] = Rotation.from_matrix(delta[:3, :3]).as_rotvec()
        out[k, 6] = dd
    out[np.arange(t), 7 + phase.astype(int)] = 1.0
    out[:, 10] = SIDES.index(side)
    return out


def apply_action(pose: np.ndarray, action: np.ndarray) -> np.ndarray:
    """The pose after one action: P T(dp + dd e_z) R(dw), in the cannula's frame."""
    step = np.eye(4)
    step[:3, 3] = action[0:3] + np.array([0.0, 0.0, action[6]])
    rot = np.eye(4)
    rot[:3, :3] = Rotation.from_rotvec(action[3:6]).as_matrix()
    return pose @ step @ rot


def replay(initial: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(T, 4, 4) poses from the initial pose and actions 0..T-2 (the last action is the stop)."""
    poses = [initial]
    for a in actions[:-1]:
        poses.append(apply_action(poses[-1], a))
    return np.stack(poses)


def random_initial_pose(
    rng: np.random.Generator,
    entry: np.ndarray,
    axis: np.ndarray,
    right: np.ndarray,
    distance_mm: tuple[float, float],
    angle_deg: tuple[float, float],
    cone_deg: float,
) -> tuple[np.ndarray, float, float]:
    """A start near the entry: the tip ``distance_mm`` from it, back along the approach
    within ``cone_deg`` of -axis; the shaft tilted ``angle_deg`` off the planned axis
    about a random perpendicular. Returns (pose, distance mm, angle deg)."""
    a = axis / np.linalg.norm(axis)
    dist = rng.uniform(*distance_mm)
    angle = np.deg2rad(rng.uniform(*angle_deg))
    off = _tilt(-a, np.deg2rad(cone_deg) * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi))
    shaft = _tilt(a, angle, rng.uniform(0, 2 * np.pi))
    return frame(entry + dist * off, shaft, right), float(dist), float(np.rad2deg(angle))


def center_initial_pose(centre: np.ndarray, ap_beam: np.ndarray, right: np.ndarray, distance_mm: float) -> np.ndarray:
    """The study's fixed start: ``distance_mm`` behind the vertebra's centre along the AP beam, pointing along it."""
    b = ap_beam / np.linalg.norm(ap_beam)
    return frame(centre - distance_mm * b, b, right)


def _tilt(axis: np.ndarray, angle: float, azimuth: float) -> np.ndarray:
    """``axis`` turned by ``angle`` towards the perpendicular at ``azimuth``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    perp = np.cos(azimuth) * u + np.sin(azimuth) * v
    return np.cos(angle) * axis + np.sin(angle) * perp
