"""Which of the detector's tip sightings ACT may trust (the recipe's motion check), and what it does
before it has seen the tip at all (``[model] probe_mm``).

A robot knows what it commanded. While the cannula is driven, its tip moves in every view that
sees it; a detection that stays on one pixel meanwhile is a false positive on some fixed
structure (a ghost tip), however confident. On the cohort's val split every rollout ACT failed
to insert had the tip out of one direction's views at the start, or out of all of them, with
such a detection in its place: ACT triangulated the ghost with the real tip and drove away.

- The motion check (``GhostCheck``): over the last ``GHOST_STEPS`` steps, all of them navigation,
  the executed translations add up to at least ``GHOST_MM`` (the landmark controller's window
  and threshold), yet a view's tip detection, above the landmark run's ``vis_threshold``, moved
  under ``GHOST_PX``. That pixel is then that view's ghost, and a tip detection within
  ``NEAR_PX`` of it counts as unseen (its visibility is zeroed in ACT's inputs) for the rest of
  the rollout. On the cohort's train episodes a tip that every view sees moves at least 0.35 px
  in 8 steps of at least 3 mm (the AP views: 4,700 windows; 0.84 px at the 1st percentile; the
  LAT views at least 4.3 px); the val ghosts traced moved 0.00 px. The sum is taken in the
  cannula's frame, which navigation barely turns.
- The probe (``ACT.probe``): while an AP or a LAT view fails to see the tip (above the
  threshold, ghosts aside), until both have seen it for ``GHOST_STEPS`` frames in a row (a
  ghost passes for a sighting until the check has had a window to catch it), the policy advances
  along its own shaft by half the expert's navigation step a query (``probe_mm``).

Training applies the same check to every cached episode's frames with the actions it executed
(``mask``), so the windows and the rollout read the same inputs; both go through ``GhostCheck``.
In a rollout a step is a query (``--query-every`` above 1 sums the steps between queries).
"""

from __future__ import annotations

import numpy as np

from xspine_data.motion import INSERTION, NAVIGATION

from ..landmarks.controller import GHOST_MM, GHOST_STEPS

__all__ = ["GHOST_MM", "GHOST_PX", "GHOST_STEPS", "NEAR_PX", "GhostCheck", "mask", "navigating", "tip_move"]

GHOST_PX = 0.1  # a tip detection that moved less than this while the cannula was driven is a ghost
NEAR_PX = 3.0  # a later detection this close to a view's ghost is the ghost again (the controller's)


def tip_move(action: np.ndarray) -> np.ndarray:
    """The tip's translation that an action (11,) commands, in the cannula's frame: the step plus
    the insertion along the shaft."""
    a = np.asarray(action, float)
    return a[0:3] + np.array([0.0, 0.0, a[6]])


def navigating(action: np.ndarray) -> bool:
    return int(np.argmax(np.asarray(action)[7:10])) == NAVIGATION


def standing(action: np.ndarray, mm: float, deg: float) -> bool:
    """Whether an action (11,) of the insertion phase moves the tip at most ``mm`` and turns it at
    most ``deg``: the episodes' last action, the stop, has no motion at all."""
    a = np.asarray(action, float)
    inserting = int(np.argmax(a[7:10])) == INSERTION
    return inserting and np.linalg.norm(tip_move(a)) <= mm and np.degrees(np.linalg.norm(a[3:6])) <= deg


class GhostCheck:
    """One rollout's motion check, a frame at a time."""

    def __init__(self, threshold: float):
        self.threshold = threshold
        self.uv: list[np.ndarray] = []  # the last GHOST_STEPS + 1 frames' tip pixels (V, 2)
        self.moves: list[np.ndarray] = []  # the commanded tip move into each of the last GHOST_STEPS frames
        self.nav: list[bool] = []  # whether that move was a navigation step
        self.ghost: np.ndarray | None = None  # (V, 2) each view's ghost pixel, NaN while it has none

    def add(self, uv: np.ndarray, vis: np.ndarray, move: np.ndarray, nav: bool) -> np.ndarray:
        """This frame's tip pixels uv (V, 2) and visibilities vis (V,), and the commanded move
        (3,) executed since the last frame (``nav``: a navigation step) -> (V,) bool: the views
        whose tip detection is a ghost."""
        uv = np.asarray(uv, np.float64)
        if self.ghost is None:
            self.ghost = np.full(uv.shape, np.nan)
        self.uv.append(uv)
        self.moves.append(np.asarray(move, np.float64))
        self.nav.append(bool(nav))
        del self.uv[: -GHOST_STEPS - 1], self.moves[:-GHOST_STEPS], self.nav[:-GHOST_STEPS]
        if len(self.uv) > GHOST_STEPS and all(self.nav) and np.linalg.norm(np.sum(self.moves, axis=0)) >= GHOST_MM:
            still = (np.linalg.norm(uv - self.uv[0], axis=1) < GHOST_PX) & (np.asarray(vis) > self.threshold)
            self.ghost[still] = uv[still]
        with np.errstate(invalid="ignore"):
            return np.linalg.norm(uv - self.ghost, axis=1) < NEAR_PX  # NaN (no ghost) compares False


def mask(uv: np.ndarray, vis: np.ndarray, executed: np.ndarray, threshold: float) -> np.ndarray:
    """An episode's tip pixels uv (T, V, 2), visibilities vis (T, V) and the actions executed from
    each frame (T, 11) -> (T, V) bool: the ghost detections, as a rollout's check finds them."""
    check = GhostCheck(threshold)
    out = np.zeros(vis.shape, bool)
    for t in range(len(vis)):
        before = executed[t - 1] if t else np.zeros(executed.shape[1])
        out[t] = check.add(uv[t], vis[t], tip_move(before), t == 0 or navigating(before))
    return out
