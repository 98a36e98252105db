"""Scene compositing: anatomy projected once per view, the cannula added per frame.

For a fixed view, the anatomy's per-material density line integrals L_m
(g/cm^2) and its log image are computed once and cached. A frame then only
needs the cannula's chord per ray (closed form): for the few pixels it
covers, I = sum_E w_E exp(-sum_m mu_m(E) L_m - mu_steel(E) rho_steel chord),
elsewhere the cached anatomy image. So a frame costs O(pixels) plus
O(cannula pixels x energies), never a re-projection. The same object serves episode synthesis and rollout.
"""

from __future__ import annotations

import numpy as np

from .cannula import CannulaSpec, chord_lengths
from .materials import MATERIALS
from .physics import Spectrum, density_from_hu, detector_weights, log_signal, mass_attenuation, nist_density
from .postprocess import quantum_noise
from .projector import Camera, Volume


def material_densities(hu: np.ndarray, materials: np.ndarray) -> np.ndarray:
    """(M, X, Y, Z) float32 g/cm^3: each voxel's density in its material's channel (``MATERIALS`` order).

    The plain-numpy formulation of ``Volume.from_ct`` (which the scene uses: no copy per material)."""
    rho = density_from_hu(hu)
    return np.stack([np.where(materials == k, rho, 0.0).astype(np.float32) for k in range(len(MATERIALS))])


class Scene:
    """Views of one volume with a cannula.

    volume : per-material densities, g/cm^3 (``Volume.from_ct``; ``MATERIALS``
    order), with its voxel -> world RAS+ mm affine; cameras : name -> Camera;
    spectrum : tube spectrum; cannula : its geometry; step_mm : ray step;
    photons : open-beam photons per pixel for quantum noise (0: none; see
    ``postprocess.quantum_noise``), one number or one per view (a crop's
    finer pixels catch fewer photons), applied by ``render`` given an rng.
    """

    def __init__(
        self,
        volume: Volume,
        cameras: dict[str, Camera],
        spectrum: Spectrum,
        cannula: CannulaSpec = CannulaSpec(),
        step_mm: float = 0.5,
        photons: float | dict[str, float] = 0.0,
    ):
        self.cameras = dict(cameras)
        self.cannula = cannula
        self.spectrum = spectrum
        self.photons = {n: float(photons[n] if isinstance(photons, dict) else photons) for n in self.cameras}
        # float32 throughout (physics.log_signal): the image's relative error
        # stays ~1e-6 against the float64 physics.log_image (tested)
        self._w = detector_weights(spectrum).astype(np.float32)
        self._mu = np.ascontiguousarray(
            np.stack([mass_attenuation(m, spectrum.energies_kev) for m in MATERIALS]).T, np.float32
        )  # (E, M) cm^2/g
        self._mu_steel = (mass_attenuation("steel", spectrum.energies_kev) * nist_density("steel")).astype(
            np.float32
        )  # (E,) 1/cm
        self._dirs, self._L, self._base = {}, {}, {}
        for name, cam in self.cameras.items():
            L = volume.line_integrals(cam, step_mm)  # (M, H, W) g/cm^2
            self._L[name] = L
            self._base[name] = self._log(L.reshape(len(MATERIALS), -1)).reshape(cam.height, cam.width)
            self._dirs[name] = cam.ray_directions()

    def _log(self, L: np.ndarray, steel_cm: np.ndarray | None = None) -> np.ndarray:
        """(M, P) g/cm^2 (+ (P,) cm of steel) -> (P,) -ln(I / I0), energy-integrating."""
        steel = np.zeros(L.shape[1], np.float32) if steel_cm is None else steel_cm.astype(np.float32)
        return log_signal(np.ascontiguousarray(L, np.float32), self._mu, self._w, self._mu_steel, steel)

    def anatomy(self, name: str) -> np.ndarray:
        """(H, W) log image of the anatomy alone."""
        return self._base[name].copy()

    def line_integrals(self, name: str) -> np.ndarray:
        """(M, H, W) g/cm^2: the cached per-material line integrals of view ``name``."""
        return self._L[name].copy()

    def render(self, pose: np.ndarray | None, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        """name -> (H, W) float32 log image (-ln I/I0) with the cannula at ``pose`` (4, 4; None: no cannula).

        With ``photons`` > 0 and an ``rng``, each image gets Poisson quantum noise
        (drawn view by view in camera order, so a seeded rng repeats exactly)."""
        out = {}
        for name, cam in self.cameras.items():
            img = self._base[name].copy()
            if pose is not None:
                win = cannula_window(cam, pose, self.cannula)
                if win is not None:
                    chord = chord_lengths(pose, cam.source, self._dirs[name][win], self.cannula)  # mm
                    hit = chord > 0
                    if hit.any():
                        sub = img[win]
                        sub[hit] = self._log(self._L[name][:, win[0], win[1]][:, hit], chord[hit] / 10.0)
                        img[win] = sub
            if self.photons[name] > 0 and rng is not None:
                img = quantum_noise(img, self.photons[name], rng)
            out[name] = img
        return out

    def project(self, points: np.ndarray) -> dict[str, np.ndarray]:
        """name -> (n, 2) pixel coordinates (u, v) of world points (n, 3)."""
        return {name: cam.project(points) for name, cam in self.cameras.items()}


def cannula_window(cam: Camera, pose: np.ndarray, cannula: CannulaSpec):
    """Pixel window (row slice, column slice) holding the cannula's projection, or None if off the image.

    Both shaft ends are projected; the window is padded by the magnified
    radius plus 2 pixels. Chords are computed only inside it."""
    ends = np.array([pose[:3, 3], pose[:3, 3] - cannula.length_mm * pose[:3, 2]])
    depth = (ends - cam.source) @ cam.world_to_camera[2, :3]
    if np.any(depth <= 1.0):  # an end at or behind the source: fall back to the whole image
        return (slice(0, cam.height), slice(0, cam.width))
    uv = cam.project(ends)
    r = cannula.outer_diameter_mm / 2
    pad = r * cam.K[0, 0] / max(depth.min() - r, 1.0) + 2.0  # an end disc projects within this of its centre
    u0, v0 = np.floor(uv.min(axis=0) - pad).astype(int)
    u1, v1 = np.ceil(uv.max(axis=0) + pad).astype(int) + 1
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, cam.width), min(v1, cam.height)
    if u1 <= u0 or v1 <= v0:
        return None
    return (slice(v0, v1), slice(u0, u1))
