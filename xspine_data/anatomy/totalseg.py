"""Read and write CTs and vertebra segmentations (NIfTI, nibabel).

Formats (TotalSegmentator's documented outputs):
- multilabel (``--ml``): one uint8 NIfTI; label names, when present, are in a
  Caret XML header extension written with extension code 0.
- folder: ``segmentations/vertebrae_L1.nii.gz`` etc., one 0/1 file per class.
- VerSe (``label_map = "verse"``, or a ``*_seg-vert_msk.nii.gz`` file under
  ``auto``): one multilabel file with VerSe's ids, see ``xspine_data.anatomy.verse``.

Whatever the input map (v1, v2 or verse), labels come back in store ids
(TotalSegmentator v2, plus the transitional vertebrae: ``levels.STORE_IDS``).
"""

from __future__ import annotations

import gzip
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import nibabel as nib
import numpy as np

from ..errors import InputError
from .levels import ALL_LEVELS, LABEL_MAPS, SPINAL_CORD_V2, STORE_IDS, level_from_structure, structure_name
from .morphometry import expected_vertebra_volume_ml

NIFTI_SUFFIXES = (".nii.gz", ".nii")
AFFINE_TOL_MM = 1e-3


@dataclass
class Volume:
    """A 3-D image: ``data`` (X, Y, Z) in its file dtype, ``affine`` (4, 4) voxel -> world RAS+ mm."""

    data: np.ndarray
    affine: np.ndarray
    path: str


@dataclass
class Segmentation:
    """Vertebra labels on the CT grid.

    labels : (X, Y, Z) uint8, store ids (TotalSegmentator v2 and ``STORE_IDS``; 0 = background).
    label_map : "v1", "v2" or "verse", the map the input used.
    map_source : how the map was decided: "header", "manifest", "folder", "file name" or "inferred (...)".
    centroids : annotated vertebra centroids (level -> world RAS+ mm), from VerSe's centroid file.
    centroids_file : the file they came from ("" if none).
    """

    labels: np.ndarray
    label_map: str
    map_source: str
    centroids: dict[str, np.ndarray] = field(default_factory=dict)
    centroids_file: str = ""


def load_volume(path: str | Path, subject: str, *, integer: bool = False) -> Volume:
    """Load a 3-D NIfTI with the checks an import needs; errors name subject and file."""
    path = Path(path)
    if not path.exists():
        raise InputError("file does not exist", subject=subject, file=str(path))
    readable = (EOFError, zlib.error, gzip.BadGzipFile, OSError, ValueError, nib.filebasedimages.ImageFileError)
    try:
        img = nib.load(str(path))
        shape = tuple(img.shape)
        while len(shape) > 3 and shape[-1] == 1:
            shape = shape[:-1]
        if len(shape) != 3:  # checked on the header, before reading any voxel
            raise InputError(
                f"expected a 3-D image. Got shape {tuple(img.shape)} instead", subject=subject, file=str(path)
            )
        scaled = getattr(img.dataobj, "slope", 1.0) != 1.0 or getattr(img.dataobj, "inter", 0.0) != 0.0
        data = img.get_fdata(dtype=np.float32) if scaled else np.asanyarray(img.dataobj)
        data = data.reshape(shape)
    except readable as e:
        raise InputError(
            f"cannot read NIfTI (truncated or corrupt?): {type(e).__name__}: {e}", subject=subject, file=str(path)
        ) from None
    if np.issubdtype(data.dtype, np.floating):
        bad = int(np.count_nonzero(~np.isfinite(data)))
        if bad:
            raise InputError(
                f"expected finite voxel values. Got {bad} NaN/inf voxels instead", subject=subject, file=str(path)
            )
        if integer:
            if not np.array_equal(data, np.rint(data)):
                raise InputError(
                    "expected integer labels. Got fractional values instead", subject=subject, file=str(path)
                )
            data = data.astype(np.uint8) if data.min() >= 0 and data.max() <= 255 else data.astype(np.int32)
    affine = np.asarray(img.affine, dtype=np.float64)
    if not np.all(np.isfinite(affine)) or abs(np.linalg.det(affine[:3, :3])) < 1e-9:
        raise InputError("expected an invertible affine", subject=subject, file=str(path))
    return Volume(data=data, affine=affine, path=str(path))


def check_same_grid(ct: Volume, other: Volume, subject: str) -> None:
    """Refuse a mask whose grid or affine differs from the CT's."""
    if ct.data.shape != other.data.shape:
        raise InputError(
            f"expected the CT grid {ct.data.shape} (from {ct.path}). Got {other.data.shape} instead",
            subject=subject,
            file=other.path,
        )
    if not np.allclose(ct.affine, other.affine, atol=AFFINE_TOL_MM, rtol=0):
        diff = float(np.abs(ct.affine - other.affine).max())
        raise InputError(
            f"expected the CT affine (from {ct.path}). Got one differing by up to {diff:.4g} mm instead",
            subject=subject,
            file=other.path,
        )


def parse_label_table(img: nib.Nifti1Image) -> dict[int, str] | None:
    """Label id -> class name from a Caret XML header extension, if any.

    TotalSegmentator writes the extension with code 0, so every extension is
    tried regardless of its code.
    """
    for ext in img.header.extensions:
        content = ext.get_content()
        raw = content if isinstance(content, bytes) else str(content).encode()
        if b"LabelTable" not in raw:
            continue
        try:
            root = ET.fromstring(raw.decode("utf-8", "replace").strip("\x00 \n"))
        except ET.ParseError:
            continue
        table = {}
        for node in root.iter("Label"):
            key = node.get("Key")
            if key is not None and key.lstrip("-").isdigit():
                table[int(key)] = (node.text or "").strip()
        return table
    return None


def label_table_extension(table: dict[int, str]) -> nib.nifti1.Nifti1Extension:
    """A Caret XML label table as TotalSegmentator writes it (code 0)."""
    rows = ['<Label Key="0" Red="0" Green="0" Blue="0" Alpha="0"><![CDATA[background]]></Label>']
    for key in sorted(table):
        rgb = [((key * m) % 255) / 255 for m in (37, 91, 157)]
        rows.append(
            f'<Label Key="{key}" Red="{rgb[0]:.3f}" Green="{rgb[1]:.3f}" Blue="{rgb[2]:.3f}" Alpha="1">'
            f"<![CDATA[{table[key]}]]></Label>"
        )
    xml = (
        "<?xml version='1.0' encoding='UTF-8'?>\n<CaretExtension>\n"
        '<VolumeInformation Index="0">\n<LabelTable>\n' + "\n".join(rows) + "\n</LabelTable>\n"
        "<VolumeType><![CDATA[Label]]></VolumeType>\n</VolumeInformation>\n</CaretExtension>\n"
    )
    return nib.nifti1.Nifti1Extension(0, xml.encode("utf-8"))


def read_segmentation(seg_path: str | Path, ct: Volume, subject: str, label_map: str = "auto") -> Segmentation:
    """Read a multilabel file or a ``segmentations/`` folder onto the CT grid (v2 ids)."""
    seg_path = Path(seg_path)
    if not seg_path.exists():
        raise InputError("segmentation does not exist", subject=subject, file=str(seg_path))
    if seg_path.is_dir():
        return _read_folder(seg_path, ct, subject)
    vol = load_volume(seg_path, subject, integer=True)
    check_same_grid(ct, vol, subject)
    raw = vol.data
    if raw.min() < 0 or raw.max() > 255:
        raise InputError(
            f"expected label ids in 0-255. Got {raw.min()}..{raw.max()} instead", subject=subject, file=str(seg_path)
        )
    table = parse_label_table(nib.load(str(seg_path)))
    if table:
        bad = sorted(k for k in table if not 0 <= k <= 255)
        if bad:
            raise InputError(
                f"expected label-table keys in 0-255. Got {bad} instead", subject=subject, file=str(seg_path)
            )
        ids = {}
        for key, name in table.items():
            lv = level_from_structure(name)
            if lv is not None:
                ids[lv] = key
            elif name == "spinal_cord":
                ids["spinal_cord"] = key
        used = _map_of_table(ids)
        source = "header" if label_map in ("auto", used) else f"header (overrides the manifest's {label_map})"
    elif label_map in ("v1", "v2"):
        ids, source, used = dict(LABEL_MAPS[label_map]), "manifest", label_map
    else:
        used, source = infer_label_map(raw, ct.affine)
        ids = dict(LABEL_MAPS[used])
    if used == "v2" and source != "header":
        ids["spinal_cord"] = SPINAL_CORD_V2
    lut = np.zeros(256, np.uint8)
    for name, key in ids.items():
        lut[key] = SPINAL_CORD_V2 if name == "spinal_cord" else STORE_IDS[name]
    return Segmentation(labels=np.take(lut, raw), label_map=used, map_source=source)


def _map_of_table(ids: dict[str, int]) -> str:
    """Which map a label table's vertebra ids follow: v1, v2, or custom (neither)."""
    vert = {lv: k for lv, k in ids.items() if lv != "spinal_cord"}
    for name, ref in LABEL_MAPS.items():
        if vert and all(ref.get(lv) == k for lv, k in vert.items()):
            return name
    return "custom"


def _read_folder(folder: Path, ct: Volume, subject: str) -> Segmentation:
    labels = np.zeros(ct.data.shape, np.uint8)
    found = 0
    v2 = LABEL_MAPS["v2"]
    for lv in ALL_LEVELS:
        f = _class_file(folder, structure_name(lv))
        if f is None:
            continue
        vol = load_volume(f, subject, integer=True)
        check_same_grid(ct, vol, subject)
        labels[vol.data > 0] = v2[lv]
        found += 1
    cord = _class_file(folder, "spinal_cord")
    if cord is not None:
        vol = load_volume(cord, subject, integer=True)
        check_same_grid(ct, vol, subject)
        labels[(vol.data > 0) & (labels == 0)] = SPINAL_CORD_V2
    if not found:
        raise InputError(
            "expected vertebrae_*.nii.gz files in the segmentation folder. Found none",
            subject=subject,
            file=str(folder),
        )
    return Segmentation(labels=labels, label_map="v2", map_source="folder")


def _class_file(folder: Path, name: str) -> Path | None:
    """``folder/name.nii.gz`` or ``folder/name.nii``, whichever exists."""
    return next((folder / (name + s) for s in NIFTI_SUFFIXES if (folder / (name + s)).exists()), None)


def infer_label_map(raw: np.ndarray, affine: np.ndarray) -> tuple[str, str]:
    """Guess v1 or v2 for a multilabel file without a label table.

    Each map reads some ids as vertebrae; the map whose vertebrae have
    plausible sizes wins (median |log(volume / expected)| over the ids it
    calls vertebrae; reading v2 organs as v1 vertebrae gives bowel-sized
    "vertebrae" and vice versa). Returns (map, explanation).
    """
    counts = np.zeros(256, np.int64)
    for z in range(0, raw.shape[2], 16):  # in slabs: no full-size int64 copy of a large mask
        counts += np.bincount(raw[:, :, z : z + 16].ravel(), minlength=256)[:256]
    voxel_ml = abs(np.linalg.det(affine[:3, :3])) / 1000.0
    scores = {}
    for name, ids in LABEL_MAPS.items():
        errs = [
            abs(np.log(counts[key] * voxel_ml / expected_vertebra_volume_ml(lv)))
            for lv, key in ids.items()
            if counts[key] > 0
        ]
        scores[name] = float(np.median(errs)) if errs else np.inf
    used = min(scores, key=scores.get)
    if not np.isfinite(scores[used]):
        return "v2", "assumed v2 (no vertebra ids under either map)"
    return used, f"inferred {used} from vertebra sizes (size error v1 {scores['v1']:.2f}, v2 {scores['v2']:.2f})"


def write_ct(path: str | Path, ct: np.ndarray, affine: np.ndarray) -> None:
    img = nib.Nifti1Image(ct.astype(np.int16), affine)
    img.header.set_xyzt_units("mm")
    nib.save(img, str(path))


def write_multilabel(path: str | Path, labels: np.ndarray, affine: np.ndarray, *, with_table: bool = True) -> None:
    """Write v2 labels as one multilabel NIfTI, optionally with the label table."""
    img = nib.Nifti1Image(labels.astype(np.uint8), affine)
    img.header.set_xyzt_units("mm")
    if with_table:
        names = {v: structure_name(k) for k, v in LABEL_MAPS["v2"].items()}
        names[SPINAL_CORD_V2] = "spinal_cord"
        present = [int(k) for k in np.unique(labels) if k in names]
        img.header.extensions.append(label_table_extension({k: names[k] for k in present}))
    nib.save(img, str(path))


def write_folder(folder: str | Path, labels: np.ndarray, affine: np.ndarray) -> None:
    """Write v2 labels as TotalSegmentator's per-class folder (vertebrae and spinal cord)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    classes = {structure_name(k): v for k, v in LABEL_MAPS["v2"].items()}
    classes["spinal_cord"] = SPINAL_CORD_V2
    present = set(int(k) for k in np.unique(labels))
    for name, key in classes.items():
        if key in present:
            img = nib.Nifti1Image((labels == key).astype(np.uint8), affine)
            nib.save(img, str(folder / f"{name}.nii.gz"))
