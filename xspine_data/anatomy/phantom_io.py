"""Write phantoms to disk as a clinical CT + TotalSegmentator or VerSe output would be.

TotalSegmentator formats, per subject ``OUT/<id>/``: ``ct.nii.gz`` (int16
HU), the masks as ``seg.nii.gz`` (v2 multilabel with the label-table
extension, ``ml``) or ``segmentations/`` (one file per class, ``folder``),
and ``truth.json`` (pedicle ground truth, world RAS+ mm).

VerSe's layout (``verse``): ``OUT/rawdata/sub-<id>/sub-<id>_ct.nii.gz`` and,
under ``OUT/derivatives/sub-<id>/``, ``sub-<id>_seg-vert_msk.nii.gz`` (VerSe
ids), ``sub-<id>_seg-subreg_ctd.json`` (the masks' centroids, axes P, I, R)
and ``truth.json``.

``OUT/manifest.csv`` lists the subjects with paths relative to OUT, ready for
``xspine-data build --manifest``.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from . import totalseg, verse
from .levels import parse_levels
from .phantom import FRACTURE_HEIGHT_LOSS, FRACTURE_KINDS, Fracture, PhantomSpec, make_phantom

FORMATS = ("ml", "folder", "verse")


def phantom_specs(n: int, seed: int, levels: str = "T1-L5", fracture_rate: float = 0.25) -> list[PhantomSpec]:
    """``n`` subject specs; subject i uses phantom seed ``seed * 1000 + i``.
    Fractures (level, kind, grade) are drawn from a generator seeded by ``seed``."""
    if n < 1:
        raise ConfigError(f"Expected at least one subject. Got {n} instead.")
    lv = parse_levels(levels)
    rng = np.random.default_rng(seed)
    specs = []
    for i in range(n):
        fractures = ()
        if rng.random() < fracture_rate:
            fractures = (
                Fracture(
                    str(rng.choice(lv)), str(rng.choice(FRACTURE_KINDS)), int(rng.choice(list(FRACTURE_HEIGHT_LOSS)))
                ),
            )
        specs.append(PhantomSpec(seed=seed * 1000 + i, levels=lv, fractures=fractures))
    return specs


def write_phantoms(
    out: str | Path, specs: list[PhantomSpec], fmt: str = "ml", prefix: str = "phantom", on_subject=None
) -> Path:
    """Generate and write each spec; return the manifest path. ``on_subject(id)`` is
    called after each subject (progress)."""
    if fmt not in FORMATS:
        raise ConfigError(f"Expected a format in {FORMATS}. Got {fmt!r} instead.", option="format")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, spec in enumerate(specs):
        sid = f"{prefix}-{i:03d}"
        ph = make_phantom(spec)
        if fmt == "verse":
            ct, seg = write_verse_subject(out, sid, ph.ct, ph.labels, ph.affine, ph.truth)
        else:
            ct, seg = write_totalseg_subject(out, sid, ph.ct, ph.labels, ph.affine, ph.truth, fmt)
        tags = "fracture" if spec.fractures else ""
        rows.append(
            {
                "subject": sid,
                "ct": ct,
                "seg": seg,
                "dataset": "phantom",
                "label_map": "verse" if fmt == "verse" else "v2",
                "tags": tags,
            }
        )
        if on_subject:
            on_subject(sid)
    manifest = out / "manifest.csv"
    with open(manifest, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return manifest


def write_totalseg_subject(out: Path, sid: str, ct, labels, affine, truth: dict, fmt: str) -> tuple[str, str]:
    """One subject as CT + TotalSegmentator output under ``out/sid``; its (ct, seg) paths relative to ``out``."""
    d = out / sid
    d.mkdir(parents=True, exist_ok=True)
    totalseg.write_ct(d / "ct.nii.gz", ct, affine)
    if fmt == "ml":
        totalseg.write_multilabel(d / "seg.nii.gz", labels, affine)
        seg = f"{sid}/seg.nii.gz"
    else:
        totalseg.write_folder(d / "segmentations", labels, affine)
        seg = f"{sid}/segmentations"
    (d / "truth.json").write_text(json.dumps(truth, indent=1))
    return f"{sid}/ct.nii.gz", seg


def write_verse_subject(out: Path, sid: str, ct, labels, affine, truth: dict) -> tuple[str, str]:
    """One subject in VerSe's layout under ``out``; its (ct, mask) paths relative to ``out``."""
    raw, der = out / "rawdata" / f"sub-{sid}", out / "derivatives" / f"sub-{sid}"
    raw.mkdir(parents=True, exist_ok=True)
    der.mkdir(parents=True, exist_ok=True)
    totalseg.write_ct(raw / f"sub-{sid}_ct.nii.gz", ct, affine)
    verse.write_mask(der / f"sub-{sid}_seg-vert_msk.nii.gz", labels, affine)
    verse.write_centroids(
        der / f"sub-{sid}_seg-subreg_ctd.json", verse.mask_centroids(labels, affine), affine, labels.shape
    )
    (der / "truth.json").write_text(json.dumps(truth, indent=1))
    return (
        f"rawdata/sub-{sid}/sub-{sid}_ct.nii.gz",
        f"derivatives/sub-{sid}/sub-{sid}{verse.MASK_SUFFIX}.nii.gz",
    )
