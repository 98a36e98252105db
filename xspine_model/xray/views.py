"""The policy's views of real images: each simulator view resampled from the real image by the
homography of a camera turned about the same source, and the cannula drawn into static images
(``ImageScene``, the ``render`` contract of ``xspine_data.sim.scene.Scene``)."""

from __future__ import annotations

import numpy as np

from xspine_data.config import SimParams
from xspine_data.errors import InputError
from xspine_data.sim.cannula import CannulaSpec, chord_lengths
from xspine_data.sim.carm import crop_camera
from xspine_data.sim.physics import detector_weights, log_signal, mass_attenuation, nist_density
from xspine_data.sim.projector import Camera, intrinsics, look_at
from xspine_data.sim.scene import cannula_window

from .images import XrayImage

#: largest side of the overlay frames written to the GIF
OVERLAY_PX = 384


def warp_into(p: np.ndarray, real: Camera, view: Camera) -> np.ndarray:
    """Resample ``p`` (seen by ``real``) into ``view``, a camera at the same source turned and zoomed."""
    import cv2
    from scipy import ndimage

    if np.linalg.norm(real.source - view.source) > 1e-6 * max(1.0, np.linalg.norm(real.source)):
        raise ValueError("warp_into needs cameras at one source")
    H = real.K @ real.world_to_camera[:3, :3] @ view.world_to_camera[:3, :3].T @ np.linalg.inv(view.K)
    H = H / H[2, 2]
    s = abs(real.K[0, 0] / view.K[0, 0])  # real pixels per view pixel (at the principal point)
    src = ndimage.gaussian_filter(p, 0.5 * np.sqrt(s * s - 1.0)) if s > 1.0 else p
    return cv2.warpPerspective(
        np.ascontiguousarray(src, np.float32),
        H,
        (view.width, view.height),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )


def policy_views(
    images: list[XrayImage], views: tuple[str, ...], sim: SimParams, centre: np.ndarray, points: np.ndarray
) -> dict[str, tuple[Camera, np.ndarray]]:
    """name -> (camera, base line-integral image) of each of the policy's ``views``, from the first
    image of each view kind."""
    by_kind = {}
    for im in images:
        by_kind.setdefault(im.view, im)
    out = {}
    for name in views:
        kind = name.split("-")[0]
        if kind not in by_kind:
            raise InputError(
                f"the policy needs an {kind.upper()} image (for its view {name}); the matrices name only "
                f"{sorted(by_kind)}",
                option="image",
            )
        im = by_kind[kind]
        up = -im.camera.world_to_camera[1, :3]  # the real image's up (rows run along -up)
        K = intrinsics(sim.sdd_mm, sim.detector_mm / sim.image_px, sim.image_px, sim.image_px)
        full = Camera(K, look_at(im.camera.source, centre, up), sim.image_px, sim.image_px)
        cam = crop_camera(full, points, sim.crop_px, sim.crop_margin_mm, sim.sid_mm) if name.endswith("-crop") else full
        out[name] = (cam, warp_into(im.p, im.camera, cam))
    return out


class ImageScene:
    """Static images with the analytic cannula rendered in: the ``render`` contract of ``sim.scene.Scene``."""

    def __init__(self, views: dict[str, tuple[Camera, np.ndarray]], spectrum, cannula: CannulaSpec):
        self.cameras = {n: c for n, (c, _) in views.items()}
        self._base = {n: np.asarray(b, np.float32) for n, (_, b) in views.items()}
        self.cannula = cannula
        self._w = detector_weights(spectrum).astype(np.float32)
        self._mu = np.ascontiguousarray(mass_attenuation("soft_tissue", spectrum.energies_kev)[:, None], np.float32)
        self._mu_steel = (mass_attenuation("steel", spectrum.energies_kev) * nist_density("steel")).astype(np.float32)
        # water-equivalent path: p of soft tissue alone against its thickness (monotonic, so invertible)
        self._L = np.linspace(0.0, 400.0, 4001, dtype=np.float32)  # g/cm^2
        self._p = log_signal(self._L[None], self._mu, self._w, self._mu_steel, np.zeros_like(self._L))
        self._dirs = {n: c.ray_directions() for n, c in self.cameras.items()}

    def anatomy(self, name: str) -> np.ndarray:
        return self._base[name].copy()

    def render(self, pose: np.ndarray | None, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        out = {}
        for name, cam in self.cameras.items():
            img = self._base[name].copy()
            win = cannula_window(cam, pose, self.cannula) if pose is not None else None
            if win is not None:
                chord = chord_lengths(pose, cam.source, self._dirs[name][win], self.cannula)  # mm
                hit = chord > 0
                if hit.any():
                    sub = img[win]
                    L = np.interp(sub[hit], self._p, self._L).astype(np.float32)
                    sub[hit] = log_signal(
                        L[None], self._mu, self._w, self._mu_steel, (chord[hit] / 10.0).astype(np.float32)
                    )
                    img[win] = sub
            out[name] = img
        return out


def overlay_scene(images: list[XrayImage], spectrum, cannula: CannulaSpec) -> ImageScene:
    """Every given image at no more than ``OVERLAY_PX`` a side, for the overlay GIF."""
    import cv2

    views = {}
    for i, im in enumerate(images):
        f = min(1.0, OVERLAY_PX / max(im.camera.width, im.camera.height))
        w, h = max(2, round(im.camera.width * f)), max(2, round(im.camera.height * f))
        sx, sy = w / im.camera.width, h / im.camera.height
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])  # pixel centres kept
        cam = Camera(S @ im.camera.K, im.camera.world_to_camera, h, w)
        base = cv2.resize(im.p, (w, h), interpolation=cv2.INTER_AREA) if f < 1 else im.p
        views[f"{i}:{im.view}"] = (cam, base)
    return ImageScene(views, spectrum, cannula)
