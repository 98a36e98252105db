"""C-arm views of a target vertebra, and crop windows rendered at a finer pitch.

AP: the beam along the mean of the vertebra's left and right planned
pedicle axes (posterior source, anterior detector), so the pedicles show as
ovals and the spinous process centred ("bull's eye"), as surgeons align
it. LAT: the beam along the patient's right (source on the left). Both
have the isocentre at the vertebra, the head at the top (rows run
caudally) and show the scene as seen from the source: on AP the patient's
right on the image's right (the view of a prone patient's back, as the
C-arm monitor shows it), on LAT anterior on the left.
Geometry follows a clinical C-arm (docs/simulator.md): 1020 mm source to
detector, 530 mm source to isocentre. Per-episode offsets rotate each view
about a random axis by up to ``max_rotation_deg`` and move its isocentre by
up to ``max_shift_mm`` per axis.

A crop is a second camera with the same source and orientation whose
detector window is the projection of the vertebra (plus a margin), sampled
with ``crop_px`` pixels: rendered at that finer pitch, not upscaled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .projector import Camera, intrinsics, look_at


@dataclass(frozen=True)
class CarmParams:
    """sdd_mm, sid_mm : source-detector and source-isocentre distances.
    detector_mm, image_px : the panel region used and its pixels (FOV at the
    isocentre = detector_mm * sid / sdd: ~100 mm, a few vertebrae).
    crop_px, crop_margin_mm : crop images and their margin round the vertebra.
    max_rotation_deg, max_shift_mm : per-episode random view offsets."""

    sdd_mm: float = 1020.0
    sid_mm: float = 530.0
    detector_mm: float = 200.0
    image_px: int = 256
    crop_px: int = 256
    crop_margin_mm: float = 8.0
    max_rotation_deg: float = 5.0
    max_shift_mm: float = 25.0


def view_axes(
    left_direction: np.ndarray, right_direction: np.ndarray, patient_right: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Unit beam directions (AP, LAT) from the planned pedicle axes (world, unit)."""
    ap = left_direction + right_direction
    ap = ap / np.linalg.norm(ap)
    lat = patient_right - (patient_right @ ap) * ap  # kept orthogonal to the AP beam
    return ap, lat / np.linalg.norm(lat)


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) Rodrigues rotation about a unit axis."""
    k = axis / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def view_camera(beam: np.ndarray, isocentre: np.ndarray, superior: np.ndarray, p: CarmParams) -> Camera:
    """A C-arm view looking along ``beam`` at ``isocentre`` (rows run along -superior)."""
    source = isocentre - p.sid_mm * beam
    up = superior - (superior @ beam) * beam
    K = intrinsics(p.sdd_mm, p.detector_mm / p.image_px, p.image_px, p.image_px)
    return Camera(K, look_at(source, isocentre, up / np.linalg.norm(up)), p.image_px, p.image_px)


def random_offsets(rng: np.random.Generator, p: CarmParams) -> dict:
    """Per-view rotation (axis, angle rad) and isocentre shift (mm), uniform within the limits."""
    out = {}
    for name in ("ap", "lat"):
        axis = rng.normal(size=3)
        out[name] = {
            "axis": (axis / np.linalg.norm(axis)).tolist(),
            "angle_rad": float(np.deg2rad(rng.uniform(-p.max_rotation_deg, p.max_rotation_deg))),
            "shift_mm": rng.uniform(-p.max_shift_mm, p.max_shift_mm, 3).tolist(),
        }
    return out


def carm_views(
    isocentre: np.ndarray,
    ap_beam: np.ndarray,
    lat_beam: np.ndarray,
    superior: np.ndarray,
    p: CarmParams,
    offsets: dict | None = None,
) -> dict[str, Camera]:
    """The AP and LAT cameras, with ``offsets`` (from ``random_offsets``) applied if given."""
    cams = {}
    for name, beam in (("ap", ap_beam), ("lat", lat_beam)):
        iso, b, up = isocentre, beam, superior
        if offsets:
            o = offsets[name]
            r = rotation(np.asarray(o["axis"]), o["angle_rad"])
            iso, b, up = isocentre + np.asarray(o["shift_mm"]), r @ beam, r @ superior
        cams[name] = view_camera(b, iso, up, p)
    return cams


def crop_camera(camera: Camera, points: np.ndarray, crop_px: int, margin_mm: float, depth_mm: float) -> Camera:
    """A square window of ``camera``'s detector round the projection of ``points`` (n, 3),
    ``margin_mm`` wider (measured at ``depth_mm`` from the source), sampled with ``crop_px`` pixels."""
    uv = camera.project(points)
    f = camera.K[0, 0]
    margin_px = margin_mm * f / depth_mm
    lo, hi = uv.min(axis=0) - margin_px, uv.max(axis=0) + margin_px
    side = float(np.max(hi - lo))
    centre = (lo + hi) / 2
    u0, v0 = centre - side / 2  # window corner, in original pixel units
    s = side / crop_px  # original pixels per crop pixel
    K = np.array(
        [
            [camera.K[0, 0] / s, 0.0, (camera.K[0, 2] - u0) / s - 0.5],  # the window's edge u0 is crop pixel -0.5
            [0.0, camera.K[1, 1] / s, (camera.K[1, 2] - v0) / s - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    return Camera(K, camera.world_to_camera, crop_px, crop_px)
