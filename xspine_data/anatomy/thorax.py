"""Ribs, costal cartilage and sternum of a phantom's thorax.

Each thoracic vertebra Tk carries rib k on either side: its head at the
body's posterolateral superior corner (the costovertebral joint), its neck
running to the transverse process's tip (the costotransverse joint), then a
shaft that turns at the rib's angle and curves round the thorax as an
elliptic arc, descending as it goes forward. Ribs 1-7 end in cartilage that
reaches the sternum, 8-10 in cartilage that joins the one above, 11-12 float.
The thorax widens from T1 down to about T8. Rib bone is a cortical shell
(1 mm) round marrow; cartilage is soft-tissue dense. They get no mask (the
store keeps vertebrae only) and never overwrite a vertebra.

Sizes (docs/phantoms.md): rib shafts 9-12 mm high and 5-7 mm thick in
adults, modelled as tubes of 4-4.5 mm radius; the sternum 30-40 mm wide and
10-12 mm thick from the level of rib 1 to that of rib 7's cartilage.
"""

from __future__ import annotations

import numpy as np

from . import sdf

HU_CARTILAGE = 140.0
#: Thorax half-width against the torso's inner wall, per rib (k = 1..12), and its depth share.
_WIDTH = ([1, 2, 3, 4, 7, 10, 12], [0.45, 0.62, 0.75, 0.85, 0.97, 1.0, 0.98])
_DEPTH = ([1, 3, 7, 12], [0.5, 0.8, 1.0, 0.95])
#: How far each rib descends (mm) from its angle to its anterior end.
_DROP = ([1, 2, 4, 8, 12], [12.0, 25.0, 45.0, 55.0, 30.0])


def rib_segments(k: int, side: float, head, tubercle, angle, torso: dict) -> tuple[list, list]:
    """Rib ``k``'s bone and cartilage as capsules ((a, b, radius), world mm).

    head, tubercle, angle : world points of the costovertebral joint, the
    costotransverse joint and the rib's angle (where the shaft turns forward)."""
    inner_a, inner_b = torso["a"] - torso["fat"] - 10.0, torso["b"] - torso["fat"] - 8.0
    ax = inner_a * float(np.interp(k, *_WIDTH))
    ax = max(ax, abs(angle[0]) / 0.95)
    by = 0.85 * inner_b * float(np.interp(k, *_DEPTH))
    phi_a = float(np.arcsin(np.clip(abs(angle[0]) / ax, 0.0, 1.0)))
    y0 = angle[1] + by * np.cos(phi_a)  # the arc's centre: it passes through the angle on its posterior half
    if k <= 7:
        phi_e = np.pi - np.arcsin(0.45)
    elif k <= 10:
        phi_e = np.pi - np.arcsin(0.75)
    else:
        phi_e = np.pi / 2 + (0.25 if k == 11 else -0.2)
    drop = float(np.interp(k, *_DROP))
    r = 4.5 if k <= 2 else 4.0
    phis = np.linspace(phi_a, phi_e, 24)
    arc = np.stack(
        [
            side * ax * np.sin(phis),
            y0 - by * np.cos(phis),
            angle[2] - drop * (phis - phi_a) / (np.pi - phi_a),
        ],
        axis=1,
    )
    path = np.vstack([head, tubercle, angle, arc[1:]])
    bone = [(a, b, r if i >= 2 else 3.5) for i, (a, b) in enumerate(zip(path[:-1], path[1:]))]
    cartilage = []
    end = arc[-1]
    if k <= 10:
        if k <= 7:
            sternum_edge = np.array([side * 15.0, inner_b - 2.0, end[2] + 8.0 + 2.0 * k])
        else:
            sternum_edge = np.array([side * 30.0, inner_b - 12.0, end[2] + 25.0])
        cartilage = [(end, sternum_edge, r)]
    return bone, cartilage


def sternum_box(ribs: dict[int, list]) -> tuple[np.ndarray, np.ndarray] | None:
    """World box of the sternum from the cartilage ends of the ribs present (1-7), or None."""
    ends = [seg[0][1] for k, seg in ribs.items() if k <= 7 and seg]
    if len(ends) < 2:
        return None
    z = np.array([e[2] for e in ends])
    y = float(np.mean([e[1] for e in ends]))
    return np.array([-18.0, y - 4.0, z.min() - 8.0]), np.array([18.0, y + 7.0, z.max() + 10.0])


def paint(axes_1d, hu, best, capsules, hu_marrow: float, hu_cortex: float | None, cortex_mm: float = 1.0) -> None:
    """Write tubes into ``hu`` where no vertebra is (``best`` >= 0): a cortical shell of
    ``cortex_mm`` round marrow, or (``hu_cortex`` None) a uniform density."""
    for a, b, r in capsules:
        a, b = np.asarray(a, float), np.asarray(b, float)
        sl, pts = sdf.subgrid(axes_1d, np.minimum(a, b) - r - 1, np.maximum(a, b) + r + 1)
        if pts.size == 0:
            continue
        d = sdf.capsule(pts, a.astype(np.float32), b.astype(np.float32), r)
        inside = (d < 0) & (best[sl] >= 0)
        value = hu_marrow if hu_cortex is None else np.where(d > -cortex_mm, hu_cortex, hu_marrow)
        hu[sl] = np.where(inside, value, hu[sl])


def paint_box(axes_1d, hu, best, lo, hi, hu_marrow: float, hu_cortex: float, cortex_mm: float = 1.5) -> None:
    """A flat bone (the sternum) as an axis-aligned box with a cortical shell."""
    sl, pts = sdf.subgrid(axes_1d, lo, hi)
    if pts.size == 0:
        return
    c, half = (lo + hi) / 2, (hi - lo) / 2
    rel = pts - c
    d = sdf.box(rel[..., 0], rel[..., 1], rel[..., 2], *half)
    inside = (d < 0) & (best[sl] >= 0)
    hu[sl] = np.where(inside, np.where(d > -cortex_mm, hu_cortex, hu_marrow), hu[sl])
