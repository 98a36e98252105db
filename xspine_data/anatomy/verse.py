"""VerSe's vertebra masks and centroid files (the VerSe 2019/2020 challenge layout).

A VerSe subject is a CT (``rawdata/sub-X/sub-X_ct.nii.gz``) with, under
``derivatives/sub-X/``:

- ``sub-X_seg-vert_msk.nii.gz``: one multilabel NIfTI on the CT grid, labels
  1-7 C1-C7, 8-19 T1-T12, 20-25 L1-L6, 26 sacrum, 27 coccyx, 28 T13;
- ``sub-X_seg-subreg_ctd.json`` (optional): the annotated centroids, a JSON
  list whose first item is ``{"direction": ["P", "I", "R"]}`` and the others
  ``{"label": 20, "X": .., "Y": .., "Z": ..}``.

Centroid coordinates are voxel coordinates of the mask's grid with its axes
reordered and flipped to the ``direction`` axis codes (VerSe 2020's
convention; its ``reorient_centroids_to`` flips a coordinate ``c`` on an axis
of ``n`` voxels to ``n - c``, we use the index flip ``n - 1 - c``: at most
one voxel apart). They are turned into world RAS+ mm through the mask's
affine. Entries holding NaN are skipped, as VerSe's own loader does.

Labels come back in store ids (``levels.STORE_IDS``): the transitional T13
and L6 keep their names; the sacrum reads as S1 and the coccyx is dropped.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import nibabel as nib
import nibabel.orientations as nio
import numpy as np

from ..errors import InputError
from . import totalseg
from .levels import STORE_IDS, VERSE_IDS, VERSE_OTHER_IDS

MASK_SUFFIX = "_seg-vert_msk"
#: centroid files beside a mask, first found wins (VerSe 2020's name, then a plain variant)
CENTROID_SUFFIXES = ("_seg-subreg_ctd.json", "_seg-vert_ctd.json")
#: annotated centroid farther than this from its mask's centroid: noted (a label off by one level, a bad mask)
CENTROID_TOL_MM = 10.0


def is_verse_mask(path: str | Path) -> bool:
    """A file named as VerSe names its vertebra masks (``*_seg-vert_msk.nii[.gz]``)."""
    return any(Path(path).name.endswith(MASK_SUFFIX + s) for s in totalseg.NIFTI_SUFFIXES)


def centroid_file(mask: str | Path) -> Path | None:
    """The centroid JSON beside a VerSe mask, if one exists."""
    mask = Path(mask)
    stem = mask.name
    for s in totalseg.NIFTI_SUFFIXES:
        if stem.endswith(s):
            stem = stem[: -len(s)]
            break
    if stem.endswith(MASK_SUFFIX):
        stem = stem[: -len(MASK_SUFFIX)]
    return next((mask.parent / (stem + s) for s in CENTROID_SUFFIXES if (mask.parent / (stem + s)).exists()), None)


def read_mask(path: str | Path, ct: totalseg.Volume, subject: str, source: str) -> totalseg.Segmentation:
    """A VerSe vertebra mask on the CT grid, in store ids, with its annotated centroids (if a file is beside it).

    Unknown labels (subregion ids, a coccyx-only file is fine) are refused, naming them."""
    path = Path(path)
    vol = totalseg.load_volume(path, subject, integer=True)
    totalseg.check_same_grid(ct, vol, subject)
    raw = vol.data
    present = {int(k) for k in np.unique(raw)} - {0}
    by_id = {v: k for k, v in VERSE_IDS.items()}
    unknown = sorted(present - set(by_id) - set(VERSE_OTHER_IDS))
    if unknown:
        raise InputError(
            f"expected VerSe vertebra labels (1-28). Got unknown label(s) {unknown} instead "
            "(a subregion mask, or not a VerSe file?)",
            subject=subject,
            file=str(path),
        )
    lut = np.zeros(max(256, int(raw.max()) + 1), np.uint8)
    for level, key in VERSE_IDS.items():
        lut[key] = STORE_IDS[level]
    labels = np.take(lut, raw.astype(np.int64, copy=False) if raw.dtype != np.uint8 else raw)
    ctd = centroid_file(path)
    centroids = read_centroids(ctd, vol, subject) if ctd is not None else {}
    return totalseg.Segmentation(
        labels=labels.astype(np.uint8),
        label_map="verse",
        map_source=source,
        centroids=centroids,
        centroids_file=str(ctd) if ctd is not None else "",
    )


def read_centroids(path: str | Path, mask: totalseg.Volume, subject: str) -> dict[str, np.ndarray]:
    """level -> annotated centroid, world RAS+ mm, from a VerSe centroid JSON on ``mask``'s grid."""
    path = Path(path)
    try:
        items = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(
            f"cannot read the centroid file ({type(e).__name__}: {e})", subject=subject, file=str(path)
        ) from None
    if not isinstance(items, list) or not items or not isinstance(items[0], dict) or "direction" not in items[0]:
        raise InputError(
            'expected a JSON list starting with {"direction": [three axis codes]}', subject=subject, file=str(path)
        )
    codes = tuple(str(c).upper() for c in items[0]["direction"])
    try:
        from_ornt = nio.axcodes2ornt(codes)
    except Exception:
        from_ornt = None
    if from_ornt is None or len(codes) != 3 or np.isnan(from_ornt).any():
        raise InputError(
            f"expected three axis codes in 'direction'. Got {codes} instead", subject=subject, file=str(path)
        )
    # ornt_transform(file -> ctd frame): axis i of the file goes to axis t[i, 0] of the ctd frame, flipped if -1
    trans = nio.ornt_transform(nio.io_orientation(mask.affine), from_ornt).astype(int)
    shape = np.array(mask.data.shape)
    by_id = {v: k for k, v in VERSE_IDS.items()}
    out = {}
    for i, d in enumerate(items[1:], start=2):
        if not isinstance(d, dict) or not {"label", "X", "Y", "Z"} <= set(d):
            raise InputError(
                f"item {i}: expected label, X, Y and Z. Got {d!r} instead", subject=subject, file=str(path)
            )
        try:
            c = [float(d["X"]), float(d["Y"]), float(d["Z"])]
            label = int(d["label"])
        except (TypeError, ValueError):
            raise InputError(
                f"item {i}: expected numbers. Got {d!r} instead", subject=subject, file=str(path)
            ) from None
        if any(math.isnan(v) for v in c):
            continue
        if label not in by_id and label not in VERSE_OTHER_IDS:
            raise InputError(f"item {i}: unknown VerSe label {label}", subject=subject, file=str(path))
        if label in VERSE_OTHER_IDS:
            continue
        ijk = np.empty(3)
        for axis, (to, flip) in enumerate(trans):
            ijk[axis] = (shape[axis] - 1 - c[to]) if flip < 0 else c[to]
        out[by_id[label]] = mask.affine[:3, :3] @ ijk + mask.affine[:3, 3]
    return out


def write_centroids(
    path: str | Path, centroids: dict[str, np.ndarray], affine: np.ndarray, shape, codes=("P", "I", "R")
):
    """Write world RAS+ centroids (level -> mm) as VerSe's JSON on a grid (``affine``, ``shape``), axes ``codes``."""
    trans = nio.ornt_transform(nio.io_orientation(affine), nio.axcodes2ornt(codes)).astype(int)
    inv = np.linalg.inv(affine)
    items: list[dict] = [{"direction": list(codes)}]
    for level in sorted(centroids, key=lambda lv: VERSE_IDS[lv]):
        ijk = inv[:3, :3] @ np.asarray(centroids[level], float) + inv[:3, 3]
        c = np.empty(3)
        for axis, (to, flip) in enumerate(trans):
            c[to] = (shape[axis] - 1 - ijk[axis]) if flip < 0 else ijk[axis]
        items.append({"label": VERSE_IDS[level], "X": round(c[0], 3), "Y": round(c[1], 3), "Z": round(c[2], 3)})
    Path(path).write_text(json.dumps(items, indent=1))


def write_mask(path: str | Path, labels: np.ndarray, affine: np.ndarray) -> None:
    """Write store-id labels as a VerSe vertebra mask (vertebrae only; other classes are dropped)."""
    lut = np.zeros(256, np.uint8)
    for level, key in STORE_IDS.items():
        if level in VERSE_IDS:
            lut[key] = VERSE_IDS[level]
    img = nib.Nifti1Image(np.take(lut, labels.astype(np.uint8)), affine)
    img.header.set_xyzt_units("mm")
    nib.save(img, str(path))


def mask_centroids(labels: np.ndarray, affine: np.ndarray) -> dict[str, np.ndarray]:
    """level -> centroid of its store-id mask voxels, world RAS+ mm."""
    by_id = {v: k for k, v in STORE_IDS.items() if k in VERSE_IDS}
    out = {}
    for key in sorted({int(k) for k in np.unique(labels)} & set(by_id)):
        idx = np.argwhere(labels == key).mean(axis=0)
        out[by_id[key]] = affine[:3, :3] @ idx + affine[:3, 3]
    return out
