"""The soft organs round a phantom's column that a C-arm sees past: lungs, airway, aorta, heart,
great veins, oesophagus and kidneys.

What lies beside a thoracic pedicle in an AP or lateral view is mostly lung: the lungs fill the
rib cage down to the diaphragm and reach back beside the vertebral bodies into the paravertebral
gutters, as far as the rib angles, and down to T12 behind the diaphragm's dome (the
costodiaphragmatic recess). Between them, in front of the column, lie the descending aorta (left
of the bodies, moving to the midline by T12), the oesophagus (an air lumen at times), the
trachea to its carina at T4-T5 and the main bronchi, the heart in front of T5-T9, and the great
veins (subclavian and brachiocephalic veins into the superior vena cava, right of the trachea,
down to the right atrium). A contrast scan enhances the arterial blood; the vein of the injected
arm often still holds undiluted contrast, far denser than any bone. Below the
diaphragm the kidneys sit beside T12-L3 in perirenal fat. Each organ is placed relative to the
vertebra beside it, so it follows the column's curve and size.

Values (docs/phantoms.md) are adult means and ranges as anatomy texts give them; the vessel count,
the contrast and air rates are our choices. Everything is drawn from the generator the caller
passes (its own substream, so adding organs does not move any other part of a phantom).

Coordinates are the phantom's world frame: x patient right, y anterior, z superior, mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import sdf
from .tissue import HU_AIR, HU_BLOOD, HU_FAT, unit_noise

HU_LUNG = -860.0
HU_KIDNEY = 35.0
#: Share of subjects scanned with intravenous contrast (arterial phase), and its aortic HU: from a
#: routine contrast chest CT (150-200) to CT angiography (300-450).
CONTRAST_RATE = 0.5
CONTRAST_HU = (150.0, 450.0)
#: The heart's chambers enhance by this share of the aorta's excess over plain blood (per subject:
#: the left heart as the aorta, the right heart mixed with unenhanced return).
HEART_SHARE = (0.6, 1.0)
#: Share of contrast scans whose injected arm's subclavian and brachiocephalic vein and superior
#: vena cava still hold undiluted contrast, and its HU; the injected arm is the right one at this
#: rate (our rates). The other veins enhance by a fifth of the aorta's excess.
BOLUS_RATE = 0.6
BOLUS_HU = (600.0, 2000.0)
RIGHT_ARM_RATE = 0.7
#: Share of subjects with air in the oesophagus.
OESOPHAGUS_AIR_RATE = 0.4
#: Pulmonary vessels per lung (branching tubes from the hilum, tapering 4 -> 1 mm radius).
VESSELS_PER_LUNG = 28


@dataclass
class Level:
    """What an organ needs to know of a vertebra: its name, body centre and body size (mm)."""

    name: str
    centre: np.ndarray
    W: float
    D: float
    H: float


class Column:
    """The column's body centre, width and depth as functions of z, and the z of any level
    (extrapolated past the column's ends at its mean spacing)."""

    def __init__(self, levels: list[Level], order: tuple[str, ...]):
        levels = sorted(levels, key=lambda v: v.centre[2])
        self.z = np.array([v.centre[2] for v in levels])
        self.x = np.array([v.centre[0] for v in levels])
        self.y = np.array([v.centre[1] for v in levels])
        self.W = np.array([v.W for v in levels])
        self.D = np.array([v.D for v in levels])
        self.index = np.array([order.index(v.name) for v in levels], float)  # decreasing as z rises
        self.order = order

    def at(self, z: float) -> tuple[float, float, float, float]:
        """(x, y, W, D) of the body at height z (held constant past the ends)."""
        return tuple(float(np.interp(z, self.z, a)) for a in (self.x, self.y, self.W, self.D))

    def level_z(self, level: str | float) -> float:
        """The z of a level's body centre; a float between levels (e.g. 4.5 for T4-T5) interpolates."""
        i = float(self.order.index(level)) if isinstance(level, str) else float(level)
        idx, z = self.index[::-1], self.z[::-1]  # increasing index
        if len(idx) == 1:
            return float(z[0] - 25.0 * (i - idx[0]))
        slope = (z[-1] - z[0]) / (idx[-1] - idx[0])
        if i < idx[0]:
            return float(z[0] + slope * (i - idx[0]))
        if i > idx[-1]:
            return float(z[-1] + slope * (i - idx[-1]))
        return float(np.interp(i, idx, z))


def paint(
    axes_1d, hu: np.ndarray, column: Column, torso: dict, rng: np.random.Generator, veins_rng: np.random.Generator
) -> dict:
    """Paint the organs into ``hu`` (soft tissue only: bone is painted over them later). The great
    veins and the heart's enhancement draw from ``veins_rng`` (added later, so the other organs
    stay where they were).

    Returns what was drawn (contrast HU or None, heart share, bolus HU or None and its arm,
    oesophageal air), for the phantom's truth."""
    t = lambda k: column.level_z(column.order.index("T1") + k - 1)  # noqa: E731 - z of level T(k), k may be fractional
    contrast = float(rng.uniform(*CONTRAST_HU)) if rng.random() < CONTRAST_RATE else None
    blood = HU_BLOOD if contrast is None else contrast
    heart_share = float(veins_rng.uniform(*HEART_SHARE))
    bolus = float(veins_rng.uniform(*BOLUS_HU)) if contrast is not None and veins_rng.random() < BOLUS_RATE else None
    arm = "right" if veins_rng.random() < RIGHT_ARM_RATE else "left"
    z = axes_1d[2]
    if z[-1] >= t(13.0) and z[0] <= t(1) + 30.0:  # the lungs' span (_lungs): no texture without them
        spacing = [float(a[1] - a[0]) if len(a) > 1 else 1.0 for a in axes_1d]
        texture = unit_noise(hu.shape, [2.5 / s for s in spacing], rng)
    lung = _lungs(axes_1d, column, torso, t, rng)
    if lung.any():
        hu[lung] = (HU_LUNG + 40.0 * texture[lung]).astype(np.float32)
    _vessels(axes_1d, hu, lung, column, t, rng, 0.7 * blood + 0.3 * HU_BLOOD)
    _heart(axes_1d, hu, column, t, rng, heart_share * blood + (1.0 - heart_share) * HU_BLOOD)
    _veins(axes_1d, hu, column, t, veins_rng, 0.2 * blood + 0.8 * HU_BLOOD, bolus, arm)
    _aorta(axes_1d, hu, column, t, rng, blood)
    air = _airway(axes_1d, hu, column, t, rng)
    _kidneys(axes_1d, hu, column, t, rng, HU_KIDNEY if contrast is None else HU_KIDNEY + 0.4 * contrast)
    return {
        "contrast_hu": contrast,
        "heart_share": heart_share,
        "bolus_hu": bolus,
        "injected_arm": arm if bolus is not None else None,
        "oesophageal_air": air,
    }


def _lungs(axes_1d, column: Column, torso: dict, t, rng) -> np.ndarray:
    """Boolean mask of both lungs, slice by slice."""
    x, y, z = axes_1d
    X, Y = np.meshgrid(x, y, indexing="ij")
    inner_a = torso["a"] - torso["fat"] - 16.0  # inside the ribs and intercostal muscle
    inner_front = torso["b"] - torso["fat"] - 14.0
    apex, dome_r, dome_l, recess = t(1) + 30.0, t(9.0), t(9.7), t(13.0)
    dome_r += rng.uniform(-8, 8)
    dome_l += rng.uniform(-8, 8)
    out = np.zeros((len(x), len(y), len(z)), bool)
    if z[-1] < recess or z[0] > apex:
        return out
    for k, zk in enumerate(z):
        if not (recess <= zk <= apex):
            continue
        xs, ys, W, D = column.at(zk)
        back = ys - D / 2 - 22.0  # the paravertebral gutters reach back to the rib angles
        yc, hy = (back + inner_front) / 2, (inner_front - back) / 2
        # the cage widens from the apex down to about T8 (the ribs' arcs, thorax.py)
        share = float(np.interp(zk, [t(8), t(4), t(2), t(1), apex], [1.0, 0.85, 0.62, 0.45, 0.05]))
        hx = inner_a * share
        cage = np.abs((X - xs) / hx) ** 2.5 + np.abs((Y - yc) / hy) ** 2.5 < 1.0
        front = np.maximum(Y - (ys + D / 2), 0.0)
        medial = np.abs(X - xs) > W / 2 + 3.0 + 0.35 * front  # the mediastinum widens forwards
        # the diaphragm: a smooth dome under each lung, highest in front of centre, lowest at the
        # back and side (no flat floor, whose edge a view would show as a straight line)
        medial = medial & (zk > recess + 15.0 * (1.0 - np.clip(np.abs(X - xs) / hx, 0.0, 1.0)) ** 2)
        m = cage & medial
        for side, dome in ((1.0, dome_r), (-1.0, dome_l)):
            u = (side * (X - xs) - 0.45 * hx) / (0.6 * hx)
            v = (Y - (yc + 0.3 * hy)) / (0.75 * hy)
            floor = recess + (dome - recess) * np.exp(-1.2 * (u**2 + v**2))
            half = side * (X - xs) > 0
            m &= ~half | (zk > floor)
        out[:, :, k] = m
    return out


def _tube(axes_1d, hu, points: np.ndarray, radii, value, where: np.ndarray | None = None) -> None:
    """Paint a polyline tube (radius per point, linearly tapered per segment as a chain of capsules)."""
    for a, b, ra, rb in zip(points[:-1], points[1:], radii[:-1], radii[1:]):
        r = max(ra, rb)
        sl, pts = sdf.subgrid(axes_1d, np.minimum(a, b) - r - 1, np.maximum(a, b) + r + 1)
        if pts.size == 0:
            continue
        ab = (b - a).astype(np.float32)
        s = np.clip(((pts - a) @ ab) / max(float(ab @ ab), 1e-9), 0.0, 1.0)
        inside = np.linalg.norm(pts - (a + s[..., None] * ab), axis=-1) < ra + (rb - ra) * s
        if where is not None:
            inside &= where[sl]
        hu[sl] = np.where(inside, value, hu[sl])


def _vessels(axes_1d, hu, lung, column: Column, t, rng, value: float) -> None:
    """Pulmonary vessels: tapering branches from each hilum into its lung (only inside the lung)."""
    zh = t(5.5)
    xs, ys, W, D = column.at(zh)
    for side in (1.0, -1.0):
        hilum = np.array([xs + side * (W / 2 + 22.0), ys + D / 2 + 12.0, zh])
        for _ in range(VESSELS_PER_LUNG):
            d = rng.normal(size=3) * np.array([0.6, 0.5, 1.0])
            d[0] = side * abs(d[0]) + side * 0.4
            d /= np.linalg.norm(d)
            length = rng.uniform(50.0, 140.0)
            bend = rng.normal(size=3) * 0.25
            pts = np.array([hilum + length * f * (d + bend * f) for f in (0.0, 0.35, 0.7, 1.0)])
            _tube(axes_1d, hu, pts.astype(np.float32), [4.0, 2.8, 1.8, 1.0], value, lung)


def _heart(axes_1d, hu, column: Column, t, rng, value: float) -> None:
    """The heart in front of T5-T9, left of centre, at ``value`` (its chambers' blood)."""
    zc = t(7.5) + rng.uniform(-10, 10)
    xs, ys, W, D = column.at(zc)
    c = np.array([xs - rng.uniform(10, 25), ys + D / 2 + rng.uniform(55, 70), zc])
    r = np.array([rng.uniform(55, 65), rng.uniform(42, 50), rng.uniform(50, 60)])
    sl, pts = sdf.subgrid(axes_1d, c - r, c + r)
    if pts.size:
        inside = np.sum(((pts - c) / r) ** 2, axis=-1) < 1.0
        hu[sl] = np.where(inside, value, hu[sl])


def _veins(axes_1d, hu, column: Column, t, rng, value: float, bolus: float | None, arm: str) -> None:
    """Subclavian veins over the first ribs into the brachiocephalic veins (the left one crossing
    in front of the arch's branches), joining behind the first right costal cartilage (T2-T3) into
    the superior vena cava, which runs down right of the ascending aorta to the right atrium (T6).
    The injected arm's veins and the cava hold ``bolus`` HU if given, the others ``value``."""
    xs, ys, W, D = column.at(t(2.8))
    front = ys + D / 2
    junction = np.array([xs + W / 2 + rng.uniform(15.0, 25.0), front + rng.uniform(38.0, 50.0), t(2.8)])
    r_svc = rng.uniform(9.0, 11.0)
    xa, ya, Wa, Da = column.at(t(6.0))
    atrium = np.array([xa + Wa / 2 + rng.uniform(15.0, 25.0), ya + Da / 2 + rng.uniform(45.0, 60.0), t(6.0)])
    xt, yt, Wt, Dt = column.at(t(1.0))
    for side, name in ((1.0, "right"), (-1.0, "left")):
        clavicle = np.array([xt + side * rng.uniform(40.0, 55.0), yt + Dt / 2 + rng.uniform(40.0, 55.0), t(1.0) + 10.0])
        arm_end = clavicle + [side * rng.uniform(55.0, 70.0), -rng.uniform(10.0, 25.0), rng.uniform(5.0, 15.0)]
        r = rng.uniform(5.5, 7.5)
        pts = np.array([arm_end, clavicle, junction]).astype(np.float32)
        _tube(axes_1d, hu, pts, [r, r, r_svc], bolus if (bolus is not None and name == arm) else value)
    cava = bolus if bolus is not None else value
    _tube(axes_1d, hu, np.array([junction, atrium]).astype(np.float32), [r_svc, r_svc], cava)


def _aorta(axes_1d, hu, column: Column, t, rng, blood: float) -> None:
    """Arch over T3-T4, descending left of the bodies, in front of them from T12, bifurcating at L4."""
    r_t, r_a = rng.uniform(11.0, 14.0), rng.uniform(8.5, 11.0)
    path, radii = [], []
    for k, lateral, front, r in (
        (3.6, 0.95, 0.35, r_t),
        (5.0, 1.0, 0.3, r_t),
        (8.0, 0.85, 0.55, r_t),
        (10.0, 0.55, 0.85, r_t),
        (12.0, 0.2, 1.1, r_a),
        (14.5, 0.25, 1.1, r_a),
        (16.0, 0.25, 1.1, r_a),
    ):
        zk = t(k)
        xs, ys, W, D = column.at(zk)
        path.append([xs - lateral * (W / 2 + 0.6 * r), ys + front * (D / 2 + r) - 0.2 * D, zk])
        radii.append(r)
    # the arch: from the top of the descending aorta forward and right to the ascending aorta
    top = np.array(path[0])
    xs, ys, W, D = column.at(top[2])
    arch = [
        top + [8.0, 20.0, 12.0],
        [xs + 5.0, ys + D / 2 + 40.0, top[2] + 14.0],
        [xs + 15.0, ys + D / 2 + 55.0, t(5.5)],
    ]
    pts = np.vstack([arch[::-1], path]).astype(np.float32)
    _tube(axes_1d, hu, pts, [r_t] * 3 + radii, blood)


def _airway(axes_1d, hu, column: Column, t, rng) -> bool:
    """Trachea to the carina (T4-T5) and the main bronchi; the oesophagus behind, air at times."""
    top, carina = t(1) + 60.0, t(4.6) + rng.uniform(-8, 8)
    r = rng.uniform(8.0, 10.5)
    xs_t, ys_t, W_t, D_t = column.at(top)
    xs_c, ys_c, W_c, D_c = column.at(carina)
    a = np.array([xs_t + 2.0, ys_t + D_t / 2 + 24.0, top])
    c = np.array([xs_c + 2.0, ys_c + D_c / 2 + 26.0, carina])
    right = c + [rng.uniform(32, 40), rng.uniform(0, 8), -rng.uniform(18, 26)]
    left = c + [-rng.uniform(42, 52), rng.uniform(-4, 6), -rng.uniform(28, 38)]
    _tube(axes_1d, hu, np.array([a, c]).astype(np.float32), [r - 1.5] * 2, HU_AIR)
    _tube(axes_1d, hu, np.array([c, right]).astype(np.float32), [0.8 * r - 1.5, 0.65 * r - 1.5], HU_AIR)
    _tube(axes_1d, hu, np.array([c, left]).astype(np.float32), [0.7 * r - 1.5, 0.6 * r - 1.5], HU_AIR)
    if rng.random() >= OESOPHAGUS_AIR_RATE:
        return False
    start = rng.uniform(t(7), t(1))
    stop = start - rng.uniform(30.0, 80.0)
    pts = []
    for zk in (start, (start + stop) / 2, stop):
        xs, ys, W, D = column.at(zk)
        pts.append([xs - 0.05 * W, ys + D / 2 + 9.0, zk])
    ra = rng.uniform(2.0, 5.0)
    _tube(axes_1d, hu, np.array(pts).astype(np.float32), [0.3 * ra, ra, 0.3 * ra], HU_AIR)
    return True


def _kidneys(axes_1d, hu, column: Column, t, rng, kidney_hu: float) -> None:
    """Kidneys beside T12-L3 (the right one lower), each in a shell of perirenal fat, below the lungs."""
    for side, level in ((1.0, 14.0), (-1.0, 13.5)):
        zc = t(level) + rng.uniform(-10, 10)
        xs, ys, W, D = column.at(zc)
        c = np.array([xs + side * (W / 2 + rng.uniform(38, 48)), ys - 0.2 * D, zc])
        r = np.array([rng.uniform(24, 30), rng.uniform(20, 26), rng.uniform(50, 60)])
        fat = r + rng.uniform(8.0, 16.0)
        sl, pts = sdf.subgrid(axes_1d, c - fat, c + fat)
        if not pts.size:
            continue
        q = pts - c
        below = hu[sl] > -500.0  # under the diaphragm: the lung's recess lies behind the upper pole
        hu[sl] = np.where(below & (np.sum((q / fat) ** 2, axis=-1) < 1.0), HU_FAT, hu[sl])
        hu[sl] = np.where(below & (np.sum((q / r) ** 2, axis=-1) < 1.0), kidney_hu, hu[sl])
