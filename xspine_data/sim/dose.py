"""Radiation dose of a bi-plane acquisition, as a medical physicist reports a C-arm's.

Per exposure of one beam (AP or LAT), free in air (no backscatter), from the
open beam's photon fluence at the detector plane Phi (photons/cm^2, nothing
in the beam) and the tube spectrum:

- air kerma at the detector plane ``K_d = Phi k``, with k the air kerma per
  unit fluence of the spectrum, sum_E f_E E (mu_en/rho)_air(E) (spekpy's
  ``get_kerma() / get_flu()``: its NIST mu_en/rho of air, 4.5e-7 uGy cm^2 per
  photon at 100 kVp and 3 mm Al; within 3 % of Hubbell and Seltzer's table
  summed by hand, tested);
- dose-area product ``DAP = K_d A_d``, A_d the irradiated field at the
  detector plane: what a DAP meter on the collimator reads, the same in
  every plane across the beam (the field's area grows as the kerma falls
  with the inverse square);
- reference air kerma ``K_a,r = K_d (SDD / (SID - 150 mm))^2`` (IEC
  60601-2-43): the air kerma at the interventional reference point, 15 cm
  from the isocentre towards the source, a patient's entrance surface.

The fluence comes from one of two exposure settings:

- **fixed technique**: the simulator's ``[sim] photons`` > 0 (the images carry
  its quantum noise): Phi = photons / (full-view pixel area);
- **automatic exposure control** otherwise (noise-free images, the default):
  the tube is set, as a C-arm's AEC sets it, so that the centre of the
  detector (the middle half of the field in each direction) gets
  ``detector_ugy`` behind the patient: K_d = detector_ugy / T, T the mean
  transmission exp(-image) there of the anatomy's own image (energy-
  integrating, without the cannula). A thick lateral view costs more than an
  AP view, as it does in the clinic. The default, 0.05 uGy a frame, is a
  flat-panel C-arm's pulsed fluoroscopy frame (typical detector entrance
  air kerma 0.03-0.1 uGy a frame; a digital acquisition frame takes 1-5 uGy).

The field of a beam is the detector region its views read: the full view's
where the policy reads it, else its crop's (a crop alone is a collimated
exposure). A crop read beside its full view is a window of the same
exposure and adds no dose.

Assumptions: an ideal collimator (the field is exactly the region read), the
spectrum as spekpy gives it after the filtration, no table or grid in the
beam, and a detector reading of the AEC in air kerma.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

#: the AEC's default detector entrance air kerma per frame, uGy (pulsed fluoroscopy on a flat panel)
DETECTOR_UGY = 0.05
#: the interventional reference point's distance from the isocentre towards the source (IEC 60601-2-43), mm
IRP_MM = 150.0


@functools.lru_cache(maxsize=16)
def kerma_per_fluence(kvp: float, al_mm: float, anode_deg: float) -> float:
    """Air kerma per photon fluence of the tube's spectrum, uGy cm^2 (spekpy, as ``physics.tube_spectrum``)."""
    import spekpy

    s = spekpy.Spek(kvp=kvp, th=anode_deg, dk=0.5)
    if al_mm > 0:
        s.filter("Al", al_mm)
    return float(s.get_kerma() / s.get_flu())


@dataclass(frozen=True)
class Exposure:
    """One beam's exposure: field_cm2 at the detector plane, kerma_ugy the open beam's air kerma there,
    dap_gycm2 (Gy cm^2) and kar_mgy (the reference air kerma, mGy)."""

    field_cm2: float
    kerma_ugy: float
    dap_gycm2: float
    kar_mgy: float


def pixel_mm(camera, sdd_mm: float) -> float:
    """A camera's pixel pitch at the detector plane, mm (its focal length in pixels is SDD / pitch)."""
    return float(sdd_mm / camera.K[0, 0])


def exposure(kerma_ugy: float, field_cm2: float, sdd_mm: float, sid_mm: float) -> Exposure:
    """The dose figures of an open-beam air kerma ``kerma_ugy`` at the detector plane over ``field_cm2``."""
    dap = kerma_ugy * 1e-6 * field_cm2
    kar = kerma_ugy * 1e-3 * (sdd_mm / (sid_mm - IRP_MM)) ** 2
    return Exposure(float(field_cm2), float(kerma_ugy), float(dap), float(kar))


def aec_kerma(image: np.ndarray, detector_ugy: float = DETECTOR_UGY) -> float:
    """The open beam's detector-plane air kerma (uGy) at which the middle half of ``image`` (-ln I/I0,
    the anatomy's) receives ``detector_ugy``."""
    h, w = image.shape
    centre = np.asarray(image, np.float64)[h // 4 : h - h // 4, w // 4 : w - w // 4]
    return float(detector_ugy / np.exp(-centre).mean())


def beam_exposures(scene, views, sim, detector_ugy: float = DETECTOR_UGY) -> dict[str, Exposure]:
    """{"ap" | "lat": Exposure} of one bi-plane shot whose images are ``views`` of ``scene``
    (``sim.scene.Scene``) under the store's ``sim`` (``config.SimParams``); see the module."""
    k = kerma_per_fluence(sim.kvp, sim.al_mm, sim.anode_deg)
    out = {}
    for beam in ("ap", "lat"):
        read = [v for v in views if v.split("-")[0] == beam]
        if not read:
            continue
        name = beam if beam in read else read[0]
        cam = scene.cameras[name]
        pitch = pixel_mm(cam, sim.sdd_mm)
        field_cm2 = cam.width * cam.height * pitch**2 / 100.0
        if sim.photons > 0:  # the fixed technique the images were rendered with
            full_pixel_cm2 = (sim.detector_mm / sim.image_px) ** 2 / 100.0
            kerma = sim.photons / full_pixel_cm2 * k
        else:
            kerma = aec_kerma(scene.anatomy(name), detector_ugy)
        out[beam] = exposure(kerma, field_cm2, sim.sdd_mm, sim.sid_mm)
    return out
