"""The dose of a bi-plane shot (``xspine_data.sim.dose``) against hand computations."""

import numpy as np
import pytest

from xspine_data.config import SimParams
from xspine_data.sim.carm import CarmParams, crop_camera, view_camera
from xspine_data.sim.dose import DETECTOR_UGY, IRP_MM, aec_kerma, beam_exposures, kerma_per_fluence

#: air's mass energy-absorption coefficient (cm^2/g), Hubbell and Seltzer (NIST X-ray mass attenuation tables)
NIST_AIR = {10: 4.742, 15: 1.334, 20: 0.5389, 30: 0.1537, 40: 0.06833, 50: 0.04098, 60: 0.03041, 80: 0.02407,
            100: 0.02325, 150: 0.02496}  # fmt: skip
KEV_J = 1.602176634e-16


def test_kerma_per_photon_is_the_spectrum_summed_over_nists_table():
    """spekpy's air kerma per fluence against sum_E f_E E (mu_en/rho)_air(E) by hand, with the table's
    values interpolated log-log over spekpy's own spectrum (100 kVp, 3 mm Al, 12 deg anode)."""
    import spekpy

    s = spekpy.Spek(kvp=100.0, th=12.0, dk=0.5)
    s.filter("Al", 3.0)
    e, phi = s.get_spectrum(edges=False)
    table_e, table_mu = np.array(list(NIST_AIR), float), np.array(list(NIST_AIR.values()))
    mu = np.exp(np.interp(np.log(e), np.log(table_e), np.log(table_mu)))
    by_hand = float((phi / phi.sum() * e * KEV_J * mu * 1e3).sum()) * 1e6  # uGy cm^2 per photon
    assert kerma_per_fluence(100.0, 3.0, 12.0) == pytest.approx(by_hand, rel=0.03)
    assert kerma_per_fluence(120.0, 3.0, 12.0) != kerma_per_fluence(80.0, 3.0, 12.0)


class _Scene:
    """What ``beam_exposures`` reads of a scene: its cameras and the anatomy's images."""

    def __init__(self, cameras, line_integral):
        self.cameras, self.value = cameras, line_integral

    def anatomy(self, name):
        cam = self.cameras[name]
        return np.full((cam.height, cam.width), self.value[name], np.float32)


def _cameras(p: CarmParams):
    iso = np.zeros(3)
    up = np.array([0.0, 0.0, 1.0])
    ap, lat = view_camera(np.array([0.0, 1.0, 0.0]), iso, up, p), view_camera(np.array([1.0, 0.0, 0.0]), iso, up, p)
    box = np.array([[-20.0, -20, -15], [20, 20, 15]])
    crop = crop_camera(ap, box, 64, 8.0, p.sid_mm)
    return {"ap": ap, "lat": lat, "ap-crop": crop}


def test_a_fixed_technique_shot_by_hand():
    """1e4 photons per 1.5625 mm pixel of a 200 mm field: K_d = N / a x k at the detector, DAP = K_d
    x 400 cm^2 a beam, K_a,r = K_d (1020 / 380)^2; a crop beside its full view adds nothing."""
    sim = SimParams(photons=1e4, image_px=128, crop_px=64)
    scene = _Scene(_cameras(sim.carm), {"ap": 3.0, "lat": 5.0, "ap-crop": 3.0})
    k = kerma_per_fluence(sim.kvp, sim.al_mm, sim.anode_deg)
    kd = 1e4 / 0.15625**2 * k  # uGy at the detector plane, open beam
    shot = beam_exposures(scene, ("ap", "lat", "ap-crop"), sim)
    assert set(shot) == {"ap", "lat"}
    for e in shot.values():
        assert e.field_cm2 == pytest.approx(400.0)
        assert e.kerma_ugy == pytest.approx(kd)
        assert e.dap_gycm2 == pytest.approx(kd * 1e-6 * 400.0)
        assert e.kar_mgy == pytest.approx(kd * 1e-3 * (1020.0 / (530.0 - IRP_MM)) ** 2)


def test_the_aec_pays_for_a_thicker_view_and_a_crop_alone_is_collimated():
    """Noise-free images: the AEC's open beam is detector_ugy / exp(-x) behind a uniform line
    integral x, so a LAT view 2 units thicker costs e^2 more; a crop read without its full view is
    a collimated exposure of the crop's field only."""
    sim = SimParams(image_px=128, crop_px=64)
    cams = _cameras(sim.carm)
    scene = _Scene(cams, {"ap": 3.0, "lat": 5.0, "ap-crop": 3.0})
    shot = beam_exposures(scene, ("ap", "lat"), sim)
    assert shot["ap"].kerma_ugy == pytest.approx(DETECTOR_UGY * np.exp(3.0), rel=1e-5)
    assert shot["lat"].dap_gycm2 / shot["ap"].dap_gycm2 == pytest.approx(np.exp(2.0), rel=1e-5)
    crop = beam_exposures(scene, ("ap-crop", "lat"), sim)["ap"]
    side_mm = 64 * 1020.0 / cams["ap-crop"].K[0, 0]
    assert crop.field_cm2 == pytest.approx(side_mm**2 / 100.0) and crop.field_cm2 < 400.0 / 3
    assert crop.kerma_ugy == pytest.approx(shot["ap"].kerma_ugy, rel=1e-5)
    img = np.full((8, 8), 9.0)
    img[2:6, 2:6] = 2.0  # only the middle half is the AEC's region
    assert aec_kerma(img, 1.0) == pytest.approx(np.exp(2.0))
