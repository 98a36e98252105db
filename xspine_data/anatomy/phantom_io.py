"""Write phantoms to disk as a clinical CT + TotalSegmentator output would be.

Per subject ``OUT/<id>/``: ``ct.nii.gz`` (int16 HU), the masks as
``seg.nii.gz`` (v2 multilabel with the label-table extension, ``ml``) or
``segmentations/`` (one file per class, ``folder``), and ``truth.json``
(pedicle ground truth, world RAS+ mm). ``OUT/manifest.csv`` lists them with
paths relative to OUT, ready for ``xspine-data build --manifest``.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from . import totalseg
from .levels import parse_levels
from .phantom import FRACTURE_HEIGHT_LOSS, FRACTURE_KINDS, Fracture, PhantomSpec, make_phantom

FORMATS = ("ml", "folder")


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
        d = out / sid
        d.mkdir(exist_ok=True)
        ph = make_phantom(spec)
        totalseg.write_ct(d / "ct.nii.gz", ph.ct, ph.affine)
        if fmt == "ml":
            totalseg.write_multilabel(d / "seg.nii.gz", ph.labels, ph.affine)
            seg = f"{sid}/seg.nii.gz"
        else:
            totalseg.write_folder(d / "segmentations", ph.labels, ph.affine)
            seg = f"{sid}/segmentations"
        (d / "truth.json").write_text(json.dumps(ph.truth, indent=1))
        tags = "fracture" if spec.fractures else ""
        rows.append(
            {
                "subject": sid,
                "ct": f"{sid}/ct.nii.gz",
                "seg": seg,
                "dataset": "phantom",
                "label_map": "v2",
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
