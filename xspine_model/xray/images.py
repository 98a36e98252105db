"""Calibrated X-ray images for run-xray: pixels (DICOM, 16-bit PNG / TIFF) to line integrals, the
3 x 4 matrices read and checked, and each image's camera recovered from its matrix (the formats are
in the docstring of ``xspine_model.xray``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xspine_data.errors import ConfigError, InputError
from xspine_data.sim.projector import Camera

IMAGE_SUFFIXES = (".dcm", ".dicom", ".png", ".tif", ".tiff")
VIEW_KINDS = ("ap", "lat")


@dataclass
class XrayImage:
    """One calibrated image: ``p`` (H, W) float32 line integrals, its camera and which view it is."""

    view: str
    p: np.ndarray
    camera: Camera
    path: str


def read_pixels(path: str | Path) -> np.ndarray:
    """(H, W) float64 pixel values of a DICOM, PNG or TIFF gray image."""
    path = Path(path)
    if not path.exists():
        raise InputError("image does not exist", file=str(path))
    suffix = path.suffix.lower()
    if suffix in (".dcm", ".dicom") or (suffix not in IMAGE_SUFFIXES and _is_dicom(path)):
        import pydicom

        try:
            ds = pydicom.dcmread(str(path))
            a = ds.pixel_array.astype(np.float64)
        except Exception as e:  # pydicom raises many types for a bad file
            raise InputError(f"cannot read DICOM ({type(e).__name__}: {e})", file=str(path)) from None
        a = a * float(getattr(ds, "RescaleSlope", 1.0)) + float(getattr(ds, "RescaleIntercept", 0.0))
        if str(getattr(ds, "PhotometricInterpretation", "MONOCHROME2")) == "MONOCHROME1":
            a = a.max() + a.min() - a  # stored inverted: bright is low
    elif suffix in (".png", ".tif", ".tiff"):
        import cv2

        a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
        if a is None:
            raise InputError("cannot read the image (truncated or not an image?)", file=str(path))
        a = a.astype(np.float64)
    else:
        raise InputError(f"expected a DICOM, PNG or TIFF image ({', '.join(IMAGE_SUFFIXES)})", file=str(path))
    if a.ndim != 2:
        raise InputError(f"expected one 2-D gray image. Got shape {a.shape} instead", file=str(path))
    if not np.isfinite(a).all():
        raise InputError("expected finite pixel values", file=str(path))
    return a


def _is_dicom(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(132)
    return head[128:132] == b"DICM"


def to_line_integrals(
    pixels: np.ndarray, log: str = "intensity", i0: float | None = None, scale: float = 4096.0, path: str = ""
) -> np.ndarray:
    """Pixels -> (H, W) float32 ``p = -ln(I/I0)`` (see the module docstring)."""
    if log == "none":
        return (pixels / scale).astype(np.float32)
    if log != "intensity":
        raise ConfigError(f"Expected log intensity or none. Got {log!r} instead.", option="log")
    top = float(i0) if i0 is not None else float(np.percentile(pixels, 99.9))
    if top <= 0:
        raise InputError(f"expected positive intensities (I0 = {top:g})", file=path)
    return np.log(top / np.clip(pixels, top * 1e-7, None)).clip(0.0, None).astype(np.float32)


def read_matrix(path: str | Path) -> dict:
    """A projection-matrix JSON: ``P`` (3, 4) float64, ``view``, ``width``, ``height``."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        P = np.asarray(d["P"], dtype=np.float64)
        view, width, height = str(d["view"]).lower(), int(d["width"]), int(d["height"])
    except FileNotFoundError:
        raise InputError("matrix file does not exist", file=str(path)) from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(
            f'expected JSON {{"view", "width", "height", "P": 3 x 4}} ({type(e).__name__}: {e})', file=str(path)
        ) from None
    if P.shape != (3, 4) or not np.isfinite(P).all():
        raise InputError(f"expected a finite 3 x 4 P. Got shape {P.shape} instead", file=str(path))
    if view not in VIEW_KINDS:
        raise InputError(f"expected view in {VIEW_KINDS}. Got {view!r} instead", file=str(path))
    return {"P": P, "view": view, "width": width, "height": height}


def camera_from_projection(P: np.ndarray, width: int, height: int, path: str = "") -> Camera:
    """K [R | t] of a 3 x 4 projection matrix (RQ decomposition), K[2, 2] = 1; P is taken with the sign that
    gives w > 0 in front of the source (any positive scale)."""
    from scipy.linalg import rq

    M = P[:, :3]
    s = np.linalg.svd(M, compute_uv=False)
    if s[-1] <= 1e-12 * s[0]:
        raise InputError("singular projection matrix (its left 3 x 3 has rank < 3)", file=path)
    if np.linalg.det(M) < 0:  # with w > 0 in front, K R has a positive determinant unless the image is mirrored
        raise InputError(
            "projection matrix with a negative determinant: a mirrored image (flip it and the matrix's u row), "
            "or P of the wrong sign (w must be > 0 in front of the source)",
            file=path,
        )
    K, R = rq(M)
    D = np.diag(np.sign(np.diag(K)))
    K, R = K @ D, D @ R  # K with a positive diagonal; det R = +1 follows from det M > 0
    t = np.linalg.solve(K, P[:, 3])
    K = K / K[2, 2]
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = R, t
    return Camera(K, w2c, height, width)


def load_images(images: list[str], matrices: list[str], log: str, i0: float | None, scale: float) -> list[XrayImage]:
    """Read and check the image/matrix pairs (sizes must agree)."""
    if len(images) != len(matrices):
        raise ConfigError(f"Expected one --matrix per --image. Got {len(images)} and {len(matrices)}.", option="matrix")
    out = []
    for img, mat in zip(images, matrices):
        m = read_matrix(mat)
        px = read_pixels(img)
        if px.shape != (m["height"], m["width"]):
            raise InputError(
                f"image is {px.shape[1]} x {px.shape[0]} px, its matrix {mat} says {m['width']} x {m['height']}",
                file=str(img),
            )
        cam = camera_from_projection(m["P"], m["width"], m["height"], str(mat))
        out.append(XrayImage(m["view"], to_line_integrals(px, log, i0, scale, str(img)), cam, str(img)))
    return out


def check_level_in_view(images: list[XrayImage], centre: np.ndarray, level: str) -> None:
    """Refuse an image in which the level's centre is behind the source or outside the image."""
    for im in images:
        cam = im.camera
        depth = (cam.world_to_camera[:3, :3] @ centre + cam.world_to_camera[:3, 3])[2]
        u, v = cam.project(centre[None])[0] if depth > 0 else (np.nan, np.nan)
        if not (depth > 0 and -0.5 <= u < cam.width - 0.5 and -0.5 <= v < cam.height - 0.5):
            raise InputError(
                f"{level} (centre {np.round(centre, 1).tolist()} mm) is not in this image: "
                + (f"it projects to pixel ({u:.0f}, {v:.0f})" if depth > 0 else "it is behind the source"),
                file=im.path,
            )
