"""X-ray physics, as DeepDRR models it, from field libraries.

- Tube spectrum: spekpy (kVp, anode angle, inherent + added Al filtration),
  photons per energy bin.
- Attenuation: xraylib's total mass attenuation coefficients (cm^2/g, with
  coherent scattering) of NIST compounds per material, and of AISI 304
  stainless steel (by element mass fractions) for the cannula.
- Density from HU: the material's NIST density scaled by the CT's
  attenuation relative to water (``density_from_hu``, documented there).
- Image: per-material density line integrals L_m (g/cm^2) per ray,
  Beer-Lambert per energy bin, an energy-integrating detector (signal
  ~ sum_E phi(E) E exp(-sum_m mu_m(E) L_m)), then the log transform
  ``-ln(I / I0)`` (I0: the same detector with nothing in the beam), which is
  the "projection" radiographs are displayed from.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from ..errors import NotFoundError, closest

#: Material name -> NIST compound (xraylib) or None for an element mixture below.
NIST = {
    "air": "Air, Dry (near sea level)",
    "soft_tissue": "Tissue, Soft (ICRU four-component)",
    "bone": "Bone, Cortical (ICRP)",
    "water": "Water, Liquid",
}
#: AISI 304 stainless steel, mass fractions (cannula and trocar).
STEEL_304 = {"Fe": 0.695, "Cr": 0.19, "Ni": 0.095, "Mn": 0.02}
STEEL_DENSITY = 8.0  # g/cm^3


@dataclass(frozen=True)
class Spectrum:
    """Photons per energy bin: energies (E,) keV (bin centres), fluence (E,) summing to 1."""

    energies_kev: np.ndarray
    fluence: np.ndarray


@functools.lru_cache(maxsize=16)
def tube_spectrum(
    kvp: float = 100.0, al_mm: float = 3.0, anode_deg: float = 12.0, bin_kev: float = 1.0, min_kev: float = 10.0
) -> Spectrum:
    """spekpy's tungsten-anode spectrum at ``kvp`` with ``al_mm`` added aluminium, rebinned to ``bin_kev``.

    Bins below ``min_kev`` are dropped (absorbed in any patient; they only cost time)."""
    import spekpy

    s = spekpy.Spek(kvp=kvp, th=anode_deg, dk=0.5)
    if al_mm > 0:
        s.filter("Al", al_mm)
    k, phi = s.get_spectrum(edges=False)
    edges = np.arange(min_kev, kvp + bin_kev, bin_kev)
    idx = np.digitize(k, edges) - 1
    ok = (idx >= 0) & (idx < len(edges) - 1)
    flu = np.bincount(idx[ok], weights=phi[ok], minlength=len(edges) - 1)
    centres = (edges[:-1] + edges[1:]) / 2
    keep = flu > 0
    return Spectrum(centres[keep], flu[keep] / flu[keep].sum())


def mass_attenuation(material: str, energies_kev: np.ndarray) -> np.ndarray:
    """(E,) total mass attenuation coefficient, cm^2/g (xraylib)."""
    import xraylib

    e = np.asarray(energies_kev, dtype=np.float64)
    if material == "steel":
        return np.array(
            [
                sum(w * xraylib.CS_Total(xraylib.SymbolToAtomicNumber(el), float(x)) for el, w in STEEL_304.items())
                for x in e
            ]
        )
    if material not in NIST:
        known = sorted(NIST) + ["steel"]
        raise NotFoundError(f"Expected a material in {known}. Got {material!r} instead.{closest(material, known)}")
    return np.array([xraylib.CS_Total_CP(NIST[material], float(x)) for x in e])


def nist_density(material: str) -> float:
    """g/cm^3 of a material's NIST compound (or of the steel)."""
    import xraylib

    if material == "steel":
        return STEEL_DENSITY
    return float(xraylib.GetCompoundDataNISTByName(NIST[material])["density"])


AIR_DENSITY = 0.001205  # g/cm^3, dry air at sea level (NIST), the floor of density_from_hu


def density_from_hu(hu: np.ndarray) -> np.ndarray:
    """Mass density (g/cm^3) from HU: rho = 1 + HU / 1000, floored at air's.

    HU measure linear attenuation relative to water at the scanner's
    effective energy, mu = mu_water (1 + HU/1000); with a material's mass
    attenuation fixed (each voxel's material class supplies it), density
    scales the same way. This is DeepDRR's conversion; it puts cortical bone
    (~1200 HU) at 2.2 g/cm^3 and cancellous bone (~250 HU) at 1.25."""
    return np.maximum(1.0 + np.asarray(hu, dtype=np.float32) / 1000.0, np.float32(AIR_DENSITY))


def intensity(line_integrals: np.ndarray, mu: np.ndarray, spectrum: Spectrum) -> np.ndarray:
    """Energy-integrating detector signal relative to the open beam.

    line_integrals : (M, ...) g/cm^2 per material; mu : (M, E) cm^2/g.
    Returns (...) in (0, 1]: sum_E phi E exp(-sum_m mu_mE L_m) / sum_E phi E."""
    w = detector_weights(spectrum)
    flat = line_integrals.reshape(len(mu), -1)  # (M, P)
    att = np.exp(-(mu.T @ flat))  # (E, P)
    return (w @ att).reshape(line_integrals.shape[1:])


def log_image(line_integrals: np.ndarray, mu: np.ndarray, spectrum: Spectrum) -> np.ndarray:
    """-ln(I / I0): 0 where nothing attenuates, larger through more (denser) matter."""
    return -np.log(intensity(line_integrals, mu, spectrum))


def detector_weights(spectrum: Spectrum) -> np.ndarray:
    """(E,) energy-integrating detector weights phi(E) E, normalised to sum to 1."""
    w = spectrum.fluence * spectrum.energies_kev
    return w / w.sum()


@njit(parallel=True, cache=True)
def log_signal(L, mu, w, extra_mu, extra):
    """Fused, float32 ``log_image`` for the scene: L (M, P) g/cm^2, mu (E, M) cm^2/g,
    w (E,) ``detector_weights``, plus one more material given directly as
    extra_mu (E,) 1/cm times extra (P,) cm (the cannula's steel; zeros for none)
    -> (P,) -ln(sum_E w_E exp(-sum_m mu_Em L_m - extra_mu_E extra)).

    One pass per pixel with nothing stored per energy; numba, not numpy,
    because numpy's matmul would go through BLAS, whose spinning threads
    slow the next ray kernel (see ``projector.Camera.ray_directions``)."""
    n_m, n_p = L.shape
    n_e = w.shape[0]
    out = np.empty(n_p, np.float32)
    for p in prange(n_p):
        acc = np.float32(0.0)
        for e in range(n_e):
            a = extra_mu[e] * extra[p]
            for m in range(n_m):
                a += mu[e, m] * L[m, p]
            acc += w[e] * np.exp(-a)
        out[p] = -np.log(max(acc, np.float32(1e-30)))
    return out
