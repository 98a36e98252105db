"""The landmark policy's closed-loop law: state estimates from the sightings, and the expert's phase
logic (move the tip to the entry, pivot onto the axis, advance to the estimated depth, stop)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from xspine_data.geometry.triangulate import camera_centres
from xspine_data.motion import ACTION_DIM, INSERTION, NAVIGATION, ORIENTATION

from .config import ENTRY, SHAFT, TARGET, TIP, Config, K, Stats


@dataclass
class Sighting:
    """One landmark at one step: ``tri`` its triangulation (None when the views that see it
    do not fix it in 3-D), ``views`` the indices of the views used (or that see it),
    ``uv`` (V, 2) its detected pixels in every view."""

    tri: object
    views: list
    uv: np.ndarray


GHOST_STEPS = 8  # the motion check's window, steps
GHOST_MM = 3.0  # and the commanded tip motion it needs, mm (a doubtful estimate steps 0.3-1 mm)
TRAIL_STEPS = 120  # with check shots, how far back the check may look for the last triangulated shot
FRESH = 0.25  # a phase ends on a prediction within this fraction of its tolerance (``Controller._fresh``)


class Controller:
    """The closed-loop law of one rollout: state estimates and the phase logic."""

    def __init__(self, cfg: Config, stats: Stats, obs):
        self.cfg, self.stats, self.side = cfg, stats, obs.side
        self.P, self.views = obs.projections, obs.views
        self.size = obs.images.shape[-2:]  # (H, W)
        lat = [i for i, v in enumerate(obs.views) if v.startswith("lat")][0]
        self.right = obs.projections[lat, 2, :3] / np.linalg.norm(obs.projections[lat, 2, :3])  # the LAT beam
        ap = [i for i, v in enumerate(obs.views) if v.startswith("ap")][0]
        self.anterior = obs.projections[ap, 2, :3] / np.linalg.norm(obs.projections[ap, 2, :3])  # the AP beam
        self.phase, self.in_phase = "navigation", 0
        self.tip = self.rot = None  # estimated tip (3,) and cannula rotation (3, 3), world
        self.static = {ENTRY: [np.zeros(3), 0.0], TARGET: [np.zeros(3), 0.0]}  # weighted sums
        self.last = np.zeros(ACTION_DIM)
        self.direction_measured = False
        self.probed = 0.0  # mm advanced along the shaft while no view saw the tip
        self.trail: list = []  # per step: (triangulated tip or None, the tip's commanded world move into it)
        self.ghost: np.ndarray | None = None  # (V, 2) pixels of a tip detection that ignored the commands
        self.blind_steps = 0  # steps since the last shot (``Config.check_shots``)
        self.blind_mm = 0.0  # tip motion commanded since the last shot, mm
        self.blind_rad = 0.0  # and turn, rad
        self.direction_fixed = False  # the last shot measured the shaft's direction
        self.insertion_checked = False
        self.shots_left: int | None = None  # what the budget still allows (None: no budget)
        self.tip_triangulated = False  # a shot has fixed the tip in 3-D (not only on a ray)
        self.tip_fixed = False  # the last shot fixed it in 3-D

    # estimates
    def _point(self, k: int) -> np.ndarray | None:
        total, weight = self.static[k]
        return total / weight if weight > 0 else None

    def _at_ghost(self, sighting: Sighting) -> bool:
        """Whether a tip sighting sits where a detection that ignored the commands sat (3 px)."""
        if self.ghost is None:
            return False
        near = [
            np.linalg.norm(sighting.uv[v] - self.ghost[v]) < 3.0
            for v in sighting.views
            if np.isfinite(self.ghost[v]).all()
        ]
        return bool(near) and all(near)

    def _follows_commands(self, tip_tri, a: np.ndarray) -> bool:
        """The motion check: while navigating, over the last ``GHOST_STEPS`` steps the triangulated tip
        must move by at least a quarter of what the policy commanded it to (when that exceeds
        ``GHOST_MM``). A detection that stays put while the cannula is driven is not the cannula (a
        false positive on some fixed structure, which the views can agree on), as a robot knows what
        it commanded. Not in insertion: a tip going into bone may be seen a step or two late at the
        cortex (one val rollout was dropped there when the check ran in every phase). With check
        shots the tip is triangulated at shots only, so the window reaches back to the last shot
        that triangulated it at least ``GHOST_STEPS`` steps before (on the val split two rollouts
        drove a false tip, seen at the same point shot after shot, out of the patient)."""
        move = self.rot @ (a[0:3] + np.array([0.0, 0.0, a[6]])) if self.rot is not None else np.zeros(3)
        self.trail.append((None if tip_tri is None else tip_tri.point, move))
        del self.trail[: -(TRAIL_STEPS if self.cfg.check_shots else GHOST_STEPS + 1)]
        if self.phase != "navigation" or tip_tri is None or len(self.trail) <= GHOST_STEPS:
            return True
        back = len(self.trail) - 1 - GHOST_STEPS
        if self.cfg.check_shots:  # the last step at least GHOST_STEPS back that triangulated the tip
            back = next((i for i in range(back, -1, -1) if self.trail[i][0] is not None), back)
        then = self.trail[back][0]
        if then is None:
            return True
        commanded = float(np.linalg.norm(sum(m for _, m in self.trail[back + 1 :])))
        return commanded <= GHOST_MM or float(np.linalg.norm(tip_tri.point - then)) >= 0.25 * commanded

    def _update(self, seen: list) -> tuple[float, bool]:
        """Fold this step's sightings into the estimates; returns (the worst residual used, mm;
        whether the tip was triangulated this step)."""
        tip = seen[TIP]
        masked = bool(tip.views) and self._at_ghost(tip)  # the detection that ignored the commands
        if not self._follows_commands(None if masked else tip.tri, self.last):
            self.ghost = np.full_like(tip.uv, np.nan)
            self.ghost[tip.views] = tip.uv[tip.views]
            self.tip, self.probed, self.trail, self.in_phase = None, 0.0, [], 0  # lost: probe as at a start
            masked = True
        if masked:
            seen = list(seen)
            seen[TIP] = Sighting(None, [], tip.uv)
        worst = 0.0
        for k in (ENTRY, TARGET):
            tri = seen[k].tri
            if tri is not None:
                w = 1.0 / (tri.residual_mm**2 + 0.25)
                self.static[k][0] = self.static[k][0] + w * tri.point
                self.static[k][1] += w
            if self.static[k][1] > 0:  # the average's spread: 1 / sqrt(sum of weights), mm
                worst = max(worst, 1.0 / np.sqrt(self.static[k][1]))
        entry, target = self._point(ENTRY), self._point(TARGET)
        seen = [s if k in (ENTRY, TARGET) or s.tri is not None else self._plausible(s) for k, s in enumerate(seen)]
        tip_tri, shaft_tri = seen[TIP].tri, seen[SHAFT].tri
        # orientation: measured from tip and shaft, else carried from the last command, else the planned axis as prior
        d_meas = None
        if tip_tri is not None and shaft_tri is not None:
            d = tip_tri.point - shaft_tri.point
            d_meas = d / np.linalg.norm(d)
            worst = max(worst, shaft_tri.residual_mm)
        elif tip_tri is not None and seen[SHAFT].views:  # the shaft point on one ray: shaft_mm from the tip
            shaft = self._on_ray(seen[SHAFT], tip_tri.point, self.cfg.shaft_mm)
            if shaft is not None:
                d_meas = (tip_tri.point - shaft) / self.cfg.shaft_mm
        self.direction_measured = d_meas is not None
        a = self.last
        if self.rot is not None:
            rot_pred = self.rot @ Rotation.from_rotvec(a[3:6]).as_matrix()
            w = self.cfg.filter if self.blind_steps == 0 else 0.0  # after moving blind, the shot decides
            self.rot = rot_pred if d_meas is None else _align(rot_pred, _blend(rot_pred[:, 2], d_meas, w))
        elif d_meas is not None:
            self.rot = _frame(d_meas, self.right)
        elif entry is not None and target is not None:
            self.rot = _frame(
                (target - entry) / np.linalg.norm(target - entry), self.right
            )  # the start is 5-25 deg off it
        # the tip: triangulated, else on the ray of the views that see it
        tip_pred = (
            None
            if self.tip is None
            else self.tip + (self.rot @ (a[0:3] + np.array([0.0, 0.0, a[6]])) if self.rot is not None else 0.0)
        )
        if tip_tri is not None:
            self.tip_triangulated = True
            meas = tip_tri.point
            w = self.cfg.filter if self.blind_steps == 0 else 0.0
            self.tip = meas if tip_pred is None else w * tip_pred + (1 - w) * meas
            return max(worst, tip_tri.residual_mm), True
        if seen[TIP].views:
            source, ray = self._ray(seen[TIP])
            others = [i for i in range(len(self.P)) if i not in seen[TIP].views]
            if tip_pred is not None:
                self.tip = source + ((tip_pred - source) @ ray) * ray
            if entry is not None and (tip_pred is None or self._inside(self.tip[None], others)[0]):
                # unseen by the other views, so not in their field: where the ray leaves it
                self.tip = self._outside(source, ray, others, entry)
        elif tip_pred is not None:
            self.tip = tip_pred
        return (max(worst, self.cfg.conf_mm) if self.tip is not None else np.inf), False

    def _plausible(self, sighting: Sighting) -> Sighting:
        """A sighting along one direction less the detections that another view of the same source
        rules out. A crop shares its full view's source, so the full view's ray through the tip
        falls at one pixel of the crop: where that pixel is outside the crop, the crop's detection
        is some other structure (on the val split a LAT crop's false tip, 45 px from where the
        LAT view saw it at its edge, sent the policy the wrong way along its ray)."""
        views = list(sighting.views)
        if len(views) < 2:
            return sighting
        rays = [self._view_ray(v, sighting.uv[v]) for v in views]
        out = [
            vj
            for j, vj in enumerate(views)
            if not any(
                i != j
                and np.linalg.norm(source - rays[j][0]) < 1.0
                and not self._inside((source + 100.0 * ray)[None], [vj])[0]
                for i, (source, ray) in enumerate(rays)
            )
        ]
        return sighting if len(out) in (0, len(views)) else Sighting(sighting.tri, out, sighting.uv)

    def _view_ray(self, v: int, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(source, unit direction) of view ``v``'s ray through pixel ``uv``."""
        ray = np.linalg.solve(self.P[v][:, :3], np.append(uv, 1.0))
        return camera_centres(self.P[v : v + 1])[0], ray / np.linalg.norm(ray)

    def _ray(self, sighting: Sighting) -> tuple[np.ndarray, np.ndarray]:
        """(source, unit direction) of the ray through a landmark seen in one direction only,
        from the finest view that sees it (a crop comes after its full view)."""
        v = sighting.views[-1]
        return self._view_ray(v, sighting.uv[v])

    def _on_ray(self, sighting: Sighting, centre: np.ndarray, radius: float) -> np.ndarray | None:
        """The point of the landmark's ray at ``radius`` from ``centre``, on the source's side
        (the shaft runs back out of the patient, towards the AP source); None if it misses."""
        source, ray = self._ray(sighting)
        b = (source - centre) @ ray
        disc = b * b - ((source - centre) @ (source - centre) - radius * radius)
        if disc < 0:
            return None
        return source + (-b - np.sqrt(disc)) * ray

    def _inside(self, points: np.ndarray, views: list) -> np.ndarray:
        """(n,) bool: whether each world point (n, 3) falls inside the image of any of ``views``."""
        if not views:
            return np.zeros(len(points), bool)
        h = np.c_[points, np.ones(len(points))] @ self.P[views].transpose(0, 2, 1)  # (n_views, n, 3)
        front = h[..., 2] > 1.0
        uv = h[..., :2] / np.where(front, h[..., 2], 1.0)[..., None]
        height, width = self.size
        return (
            front & (uv[..., 0] > -0.5) & (uv[..., 0] < width - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < height - 0.5)
        ).any(axis=0)

    def _outside(self, source: np.ndarray, ray: np.ndarray, others: list, entry: np.ndarray) -> np.ndarray:
        """The tip seen along one ray only, placed where the ray crosses the edge of the field of the
        views that do not see it, at the crossing on the side the cannula comes from: behind the patient
        (the AP source's side) and on the pedicle's side, as a cannula enters from the skin. The AP
        views' ray is told apart by the first, the LAT views' ray (which crosses the AP field from the
        LAT source's side to the other) by the second: a right pedicle's cannula is on the patient's
        right whichever side the LAT source is on. The point nearest the entry if the ray never
        crosses their field."""
        s = np.arange(0.0, 2000.0, 2.0)
        pts = source + s[:, None] * ray
        inside = np.flatnonzero(self._inside(pts, others))
        if not len(inside):
            return source + ((entry - source) @ ray) * ray
        first, last = pts[max(inside[0] - 1, 0)], pts[min(inside[-1] + 1, len(s) - 1)]
        approach = -self.anterior + self.right * (1.0 if self.side == 1 else -1.0)
        return first if (first - entry) @ approach >= (last - entry) @ approach else last

    # shots
    def _predicted(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(tip, rotation) after the last command, as the next step's update will predict them."""
        a = self.last
        rot = None if self.rot is None else self.rot @ Rotation.from_rotvec(a[3:6]).as_matrix()
        if self.tip is None:
            return None, rot
        return self.tip + (rot @ (a[0:3] + np.array([0.0, 0.0, a[6]])) if rot is not None else 0.0), rot

    @property
    def wants_shot(self) -> bool:
        """Whether the next step needs a shot (``Config.check_shots``): nothing to act on yet or the tip
        not seen, the predicted error past ``check_mm``, or the prediction at a phase's end (a phase is
        left on a measured tip or shaft only, so that is checked; the insertion's end once)."""
        entry, target = self._point(ENTRY), self._point(TARGET)
        if self.phase == "done":
            return False
        c, budget = self.cfg, self.stats.phase_steps
        if self.rot is None or entry is None or target is None:
            return True
        if self.tip is None or not self.tip_fixed:  # probing, or driving a tip placed on one ray
            return self.blind_mm >= c.check_unfixed_mm
        if self.blind_mm * c.motion_error > c.check_mm:
            return True
        tip, rot = self._predicted()
        axis = (target - entry) / np.linalg.norm(target - entry)
        err = float(np.linalg.norm(entry - tip))
        mm, rad = _motion(self.last)
        if self.phase == "navigation":
            return err <= c.tol_mm * (1.0 + (self.in_phase + 1) / max(budget[0], 1)) and not self._fresh(False, mm, rad)
        if self.phase == "orientation":
            slack = 1.0 + (self.in_phase + 1) / max(budget[1], 1)
            angle = float(np.arccos(np.clip(rot[:, 2] @ axis, -1.0, 1.0)))
            ends = angle <= np.deg2rad(c.tol_deg) * slack and err <= 2 * c.tol_mm * slack
            return ends and not self._fresh(True, mm, rad)
        left = float(np.linalg.norm(target - entry) - (tip - entry) @ axis)
        return not self.insertion_checked and left <= 0.25

    def _fresh(self, direction: bool, mm: float = 0.0, rad: float = 0.0) -> bool:
        """With check shots, whether the estimate the last shot measured (its tip, and with
        ``direction`` its shaft's direction) still holds after the motion commanded since (and
        ``mm``, ``rad`` more): its predicted error, ``motion_error`` times that motion, within
        ``FRESH`` of the phase's tolerance. A phase may then end on the prediction: a check shot
        that showed the tip a step short of its goal needs no second one after that step (on the
        val split every pedicle took two shots in a row at each phase's end)."""
        c = self.cfg
        return (
            c.check_shots
            and self.tip_fixed
            and (self.direction_fixed or not direction)
            and (self.blind_mm + mm) * c.motion_error <= FRESH * c.tol_mm
            and (self.blind_rad + rad) * c.motion_error <= FRESH * np.deg2rad(c.tol_deg)
        )

    # control
    def step(self, seen: list | None) -> np.ndarray:
        """The next action from this step's sightings, or (None: no new shot) from the estimates moved by
        the policy's own last command alone."""
        if seen is None:
            seen = [Sighting(None, [], np.full((len(self.P), 2), np.nan)) for _ in range(K)]
            mm, rad = _motion(self.last)
            self.blind_mm, self.blind_rad = self.blind_mm + mm, self.blind_rad + rad
            worst, measured = self._update(seen)
            # the motion is known and the estimates hold still between shots, so a blind step has no
            # noisy estimate to jump on: a full step (the next shot checks where it led)
            worst = 0.0 if self.tip is not None else worst
            self.blind_steps += 1
        else:
            worst, measured = self._update(seen)
            self.blind_steps, self.blind_mm, self.blind_rad, self.tip_fixed = 0, 0.0, 0.0, measured
            self.direction_fixed = self.direction_measured
            self.insertion_checked = self.insertion_checked or self.phase == "insertion"
        return self._act(worst, measured)

    def _act(self, worst: float, measured: bool) -> np.ndarray:
        entry, target = self._point(ENTRY), self._point(TARGET)
        a = np.zeros(ACTION_DIM)
        a[10] = self.side
        spent = self.cfg.check_shots and self.shots_left == 0  # no shot left: nothing new will be seen
        if self.tip is None and entry is not None and self.probed < self.cfg.probe_mm and not spent:
            # no view sees the tip: the start points into the patient, so advance along the shaft until one does
            step = min(0.5 * self.stats.step_mm, self.cfg.probe_mm - self.probed)
            self.probed += step
            a[2], a[7 + NAVIGATION] = step, 1.0
            self.last = a
            return a
        if (
            self.tip is None
            or (spent and not self.tip_triangulated)  # no shot left to find a tip guessed on a ray: never blind
            or self.rot is None
            or entry is None
            or target is None
            or not np.isfinite(worst)
            or self.phase == "done"
        ):
            a[7 + (INSERTION if self.phase in ("insertion", "done") else NAVIGATION)] = 1.0
            self.last = a
            return a  # nothing reliable to act on: hold still
        c = self.cfg
        scale = 1.0 / (1.0 + (worst / c.conf_mm) ** 2)  # confidence: a doubtful estimate, a small step
        axis = (target - entry) / np.linalg.norm(target - entry)
        err = entry - self.tip
        z = self.rot[:, 2]
        angle = float(np.arccos(np.clip(z @ axis, -1.0, 1.0)))
        budget = self.stats.phase_steps
        self.in_phase += 1
        # with check shots and none left, a phase ends on the estimate alone (no shot can check it)
        # leave it only on a triangulated tip (or with check shots one a shot fixed a short move ago)
        if self.phase == "navigation" and (measured or spent or self._fresh(False)):
            slack = 1.0 + self.in_phase / max(budget[0], 1)  # the tolerance widens once the phase runs long
            if np.linalg.norm(err) <= c.tol_mm * slack:
                self.phase, self.in_phase = "orientation", 1
        if self.phase == "orientation" and (self.direction_measured or spent or self._fresh(True)):  # a measured shaft
            slack = 1.0 + self.in_phase / max(budget[1], 1)
            if angle <= np.deg2rad(c.tol_deg) * slack and np.linalg.norm(err) <= 2 * c.tol_mm * slack:
                self.phase, self.in_phase = "insertion", 1
        move = np.zeros(3)
        turn = np.zeros(3)
        if self.phase == "navigation":
            move = _limit(c.gain * err, self.stats.step_mm * scale)
            a[7 + NAVIGATION] = 1.0
        elif self.phase == "orientation":
            if np.linalg.norm(err) > c.tol_mm:  # the entry estimate still settles: small corrections
                move = _limit(c.gain * err, 0.25 * self.stats.step_mm * scale)
            n = np.cross(z, axis)
            if np.linalg.norm(n) > 1e-12:
                turn = n / np.linalg.norm(n) * min(c.gain * angle, self.stats.step_rad * scale)
            a[7 + ORIENTATION] = 1.0
        else:  # insertion: along the shaft only, to the estimated target depth
            left = float(np.linalg.norm(target - entry) - (self.tip - entry) @ axis)
            a[7 + INSERTION] = 1.0
            if left <= 0.25 or self.in_phase > 2 * max(budget[2], 1):
                self.phase = "done"
            else:
                a[6] = min(max(c.gain * left, 0.25), self.stats.insert_mm * max(scale, 0.25), left)
        a[0:3] = self.rot.T @ move
        a[3:6] = self.rot.T @ turn
        self.last = a
        return a


def _motion(a: np.ndarray) -> tuple[float, float]:
    """(tip motion mm, turn rad) that action ``a`` commands."""
    return float(np.linalg.norm(a[0:3] + np.array([0.0, 0.0, a[6]]))), float(np.linalg.norm(a[3:6]))


def _blend(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """Unit vector between unit ``a`` (weight w) and ``b`` (weight 1 - w)."""
    v = w * a + (1 - w) * b
    return v / np.linalg.norm(v)


def _limit(v: np.ndarray, most: float) -> np.ndarray:
    n = np.linalg.norm(v)
    return v if n <= most else v * (most / n)


def _frame(z: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(3, 3) rotation with third column ``z`` and first column as near ``right`` as is orthogonal."""
    x = right - (right @ z) * z
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _align(rot: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``rot`` turned by the smallest rotation that takes its third column onto unit ``z``."""
    n = np.cross(rot[:, 2], z)
    s, cos = np.linalg.norm(n), float(np.clip(rot[:, 2] @ z, -1.0, 1.0))
    if s < 1e-12:
        return rot
    return Rotation.from_rotvec(n / s * np.arctan2(s, cos)).as_matrix() @ rot
