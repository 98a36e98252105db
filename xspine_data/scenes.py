"""Scenes for a planned vertebra: the one simulator API of episode synthesis and rollout.

``open_scene(store, subject, level, sim, offsets)`` reads what the earlier
stages stored and returns a ``sim.scene.Scene`` with the four views
(``VIEWS``: AP, LAT, AP-crop, LAT-crop) of that vertebra:

- the CT (HU and material codes) from the subject's import store, laid out
  once per subject for the ray kernel (``load_volume``; reuse it across the
  vertebrae and episodes of a subject by passing ``volume=``);
- the view geometry from the plan (``vertebra_frame``): AP along the mean of
  the planned left and right pedicle axes, LAT along the patient's right,
  the isocentre at the vertebra mesh's centroid, rows running caudally
  along the fitted vertebra frame's superior axis, crops round the mesh;
- per-episode view offsets (``sim.carm.random_offsets``) if given.

``observe(scene, pose, views, noise)`` is the one way images leave the
simulator: quantised to the episode store's uint16 (``IMAGE_SCALE`` units
per unit of -ln(I/I0), so clipped at 65535 / 4096 = 16) and read back, so
rollouts see exactly what training saw (near end-on steel reaches about 33
unclipped).

A side whose plan has no axis (a rejected, unfitted vertebra) takes the
other side's axis mirrored in the vertebra's sagittal plane; a vertebra
with neither has no views (``InputError``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import VIEW_NAMES, SimParams
from .errors import InputError
from .sim.carm import carm_views, crop_camera, view_axes
from .sim.projector import Camera, Volume
from .sim.quantise import IMAGE_SCALE, dequantise, quantise  # noqa: F401  (IMAGE_SCALE: part of this API)
from .sim.scene import Scene

VIEWS: tuple[str, ...] = VIEW_NAMES  # ap, lat, ap-crop, lat-crop


def observe(
    scene: Scene, pose: np.ndarray | None, views: tuple[str, ...], noise: np.random.Generator | None = None
) -> np.ndarray:
    """(V, H, W) float32 -ln(I/I0) of ``views`` with the cannula at ``pose``, exactly as an episode stores them."""
    frames = scene.render(pose, noise)
    return np.stack([dequantise(quantise(frames[v])) for v in views])


@dataclass(frozen=True)
class VertebraFrame:
    """Where a vertebra's views look: world RAS+ mm, unit vectors.

    axes : side -> planned pedicle axis (entry -> target) actually used;
    points : mesh vertices the crops are framed round."""

    subject: str
    level: str
    isocentre: np.ndarray
    ap_beam: np.ndarray
    lat_beam: np.ndarray
    superior: np.ndarray
    right: np.ndarray
    axes: dict
    points: np.ndarray


def _rows(store, subject: str, level: str) -> dict[str, dict]:
    import pyarrow.compute as pc

    t = store.read_table("trajectories")
    if t is None:
        raise InputError(
            "no trajectories table (build the plan stage first)", subject=subject, file=store.table_path("trajectories")
        )
    t = t.filter(pc.and_(pc.equal(t["subject"], subject), pc.equal(t["level"], level)))
    rows = {r["side"]: r for r in t.to_pylist()}
    if not rows:
        raise InputError(
            f"no planned trajectories for {level} (build the plan stage first)",
            subject=subject,
            file=store.table_path("trajectories"),
        )
    return rows


def vertebra_frame(store, subject: str, level: str, rows: dict[str, dict] | None = None) -> VertebraFrame:
    """The view geometry of one vertebra from its plan and mesh.

    rows : side -> its trajectories row (needs key, import_key, reason,
    direction); read from the store's table if not given (the episodes
    stage passes them: tables are written at the end of a build)."""
    rows = rows or _rows(store, subject, level)
    row = next(iter(rows.values()))
    where = store.object_path("plan", row["key"])
    plan = store.open_object("plan", row["key"])
    if "pose" not in plan:
        raise InputError(f"{level} has no fitted plan ({row['reason']})", subject=subject, file=where)
    pose = np.asarray(plan["pose"][...])
    right, superior = pose[:3, 0] / np.linalg.norm(pose[:3, 0]), pose[:3, 2] / np.linalg.norm(pose[:3, 2])
    g = store.open_object("import", row["import_key"])
    points = np.asarray(g[f"meshes/{level}/vertices"][...], np.float64)
    axes = pedicle_axes({side: np.asarray(r["direction"], float) for side, r in rows.items()}, right)
    if axes is None:
        raise InputError(f"{level} has no planned pedicle axis to aim the views along", subject=subject, file=where)
    ap, lat = view_axes(axes["left"], axes["right"], right)
    return VertebraFrame(subject, level, points.mean(axis=0), ap, lat, superior, right, axes, points)


def pedicle_axes(directions: dict[str, np.ndarray], right: np.ndarray) -> dict[str, np.ndarray] | None:
    """Unit left and right axes from the plan's directions (zero: none); a missing side
    is the other mirrored in the sagittal plane (normal ``right``); None if neither."""
    axes = {s: d / np.linalg.norm(d) for s, d in directions.items() if np.linalg.norm(d) > 0.5}
    for side, other in (("left", "right"), ("right", "left")):
        if side not in axes and other in axes:
            axes[side] = axes[other] - 2.0 * (axes[other] @ right) * right
    return axes if len(axes) == 2 else None


def cameras(
    frame: VertebraFrame, sim: SimParams, offsets: dict | None = None, views: tuple[str, ...] = VIEWS
) -> dict[str, Camera]:
    """The cameras (``VIEWS`` order, those in ``views``) of a vertebra, with per-episode ``offsets`` if given."""
    p = sim.carm
    full = carm_views(frame.isocentre, frame.ap_beam, frame.lat_beam, frame.superior, p, offsets)
    out = dict(full)
    for name, cam in full.items():
        out[f"{name}-crop"] = crop_camera(cam, frame.points, p.crop_px, p.crop_margin_mm, p.sid_mm)
    return {k: out[k] for k in VIEWS if k in views}


def load_volume(store, subject: str, import_key: str) -> Volume:
    """The subject's CT as per-material densities laid out for the ray kernel."""
    where = store.object_path("import", import_key)
    g = store.open_object("import", import_key)
    try:
        hu = np.asarray(g["ct"][...])
        materials = np.asarray(g["materials"][...])
        affine = np.asarray(g.attrs["affine"], float)
    except KeyError as e:
        raise InputError(f"subject store lacks {e}", subject=subject, file=where) from None
    return Volume.from_ct(hu, materials, affine)


def open_scene(
    store, subject: str, level: str, sim: SimParams, offsets: dict | None = None, volume: Volume | None = None
) -> Scene:
    """A scene of ``subject``'s ``level`` with the four views; anatomy projected once, the cannula per frame."""
    rows = _rows(store, subject, level)  # read the table once for the frame and the volume
    frame = vertebra_frame(store, subject, level, rows)
    if volume is None:
        volume = load_volume(store, subject, next(iter(rows.values()))["import_key"])
    cams = cameras(frame, sim, offsets)
    return Scene(volume, cams, sim.spectrum(), sim.cannula, step_mm=sim.step_mm, photons=photons_per_view(cams, sim))


def photons_per_view(cams: dict[str, Camera], sim: SimParams) -> dict[str, float]:
    """``sim.photons`` is per pixel of the full views; a crop's pixels are smaller
    on the detector by (f_full / f_crop)^2 in area, and catch that many fewer."""
    f_full = sim.sdd_mm / (sim.detector_mm / sim.image_px)
    return {n: sim.photons * (f_full / c.K[0, 0]) ** 2 for n, c in cams.items()}
