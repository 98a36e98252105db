"""Foreign X-rays: DRRs of a store's vertebra rendered with physics other than the store's, written as
calibrated DICOM images (with their projection-matrix JSON) for ``run-xray``.

What differs from the simulator the policy was trained in (``Physics``): the
tube voltage and filtration (another spekpy spectrum), a finer detector
(``image_px`` over the same detector: the policy's views are resampled),
a Gaussian detector blur, Poisson quantum noise, and a display gamma on
the intensity (``I/I0 -> (I/I0)^gamma``, which scales the line integrals).
The C-arm poses are those ``eval`` draws for the same (seed, trajectory,
repeat), so a rollout on these images starts where the in-simulator one
does, and the grades compare the physics alone.

Written per case: ``ap.dcm``, ``lat.dcm`` (16-bit MONOCHROME2, linear in
the detected intensity, ``i0`` the open beam) and ``ap.json``, ``lat.json``
(``xspine_model.xray``'s matrix format).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xspine_data.config import SimParams
from xspine_data.scenes import cameras, load_volume, vertebra_frame
from xspine_data.sim.scene import Scene


@dataclass(frozen=True)
class Physics:
    """The foreign imaging chain (defaults: a plausible real C-arm unlike the store's 100 kVp, 3 mm Al)."""

    kvp: float = 80.0
    al_mm: float = 1.0
    image_px: int = 256
    blur_px: float = 1.0  # detector PSF, sigma in written pixels
    photons: float = 2e4  # open-beam photons per written pixel (0: no noise)
    gamma: float = 0.8
    i0: float = 60000.0  # the open beam's pixel value

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def write_dicom(path: Path, pixels: np.ndarray, description: str) -> None:
    """A 16-bit MONOCHROME2 DX image (pydicom), pixels linear in the detected intensity."""
    from pydicom import Dataset
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.1.1"  # Digital X-Ray Image Storage - For Presentation
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID
    ds.Modality, ds.SeriesDescription = "DX", description[:64]
    ds.PatientName, ds.PatientID = "xspine^foreign", "xspine-foreign"
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    ds.PixelIntensityRelationship = "LIN"
    ds.PixelData = np.ascontiguousarray(pixels, dtype="<u2").tobytes()
    ds.save_as(str(path), enforce_file_format=True)


def render_case(store, row: dict, offsets: dict, sim: SimParams, physics: Physics, seed: int, out: Path, volume=None):
    """Write the AP and LAT images of ``row``'s vertebra with ``offsets`` under ``out``; returns
    ([images], [matrices])."""
    from scipy import ndimage

    t = store.read_table("trajectories")
    by_side = {r["side"]: r for r in t.to_pylist() if r["subject"] == row["subject"] and r["level"] == row["level"]}
    vf = vertebra_frame(store, row["subject"], row["level"], by_side)
    geometry = dataclasses.replace(sim, image_px=physics.image_px, kvp=physics.kvp, al_mm=physics.al_mm)
    cams = cameras(vf, geometry, offsets, ("ap", "lat"))
    volume = volume if volume is not None else load_volume(store, row["subject"], row["import_key"])
    scene = Scene(volume, cams, geometry.spectrum(), sim.cannula, step_mm=sim.step_mm)
    rng = np.random.default_rng([seed, 7])
    out.mkdir(parents=True, exist_ok=True)
    images, matrices = [], []
    for name, cam in cams.items():
        intensity = np.exp(-scene.anatomy(name).astype(np.float64))  # I / I0
        if physics.blur_px > 0:
            intensity = ndimage.gaussian_filter(intensity, physics.blur_px)
        if physics.photons > 0:
            intensity = rng.poisson(intensity * physics.photons) / physics.photons
        intensity = np.clip(intensity, 1.0 / physics.i0, None) ** physics.gamma
        pixels = np.clip(np.rint(physics.i0 * intensity), 1, 65535).astype(np.uint16)
        img, mat = out / f"{name}.dcm", out / f"{name}.json"
        write_dicom(img, pixels, f"xspine foreign DRR {row['trajectory']} {name}")
        mat.write_text(json.dumps({"view": name, "width": cam.width, "height": cam.height, "P": cam.P.tolist()}))
        images.append(str(img))
        matrices.append(str(mat))
    return images, matrices
