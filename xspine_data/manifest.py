"""Input manifests: which subjects go into a dataset (CSV or Parquet).

Columns: ``subject`` (id of [A-Za-z0-9._-]+, unique), ``ct`` (NIfTI path or a
``phantom:`` URI), ``seg`` (multilabel NIfTI or ``segmentations/`` folder;
empty for phantoms), optional ``dataset``, ``label_map`` (v1, v2, verse or
auto) and ``tags``. Relative paths resolve against the manifest's folder; ``~`` is
expanded.

An unknown column or an unreadable manifest refuses the whole manifest
(before any work). A bad row (unsafe or duplicate id, missing seg, bad
label_map) fails only that subject; the others build.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import pandas as pd

from .errors import InputError, ManifestError, closest

REQUIRED = ("subject", "ct", "seg")
OPTIONAL = ("dataset", "label_map", "tags")
SAFE_ID = re.compile(r"[A-Za-z0-9._-]+")
LABEL_MAPS = ("auto", "v1", "v2", "verse")


@dataclass(frozen=True)
class SubjectInput:
    """One manifest row, paths made absolute. ``seg`` is None for phantoms."""

    subject: str
    ct: str
    seg: str | None
    dataset: str
    label_map: str
    tags: str
    row: int

    @property
    def is_phantom(self) -> bool:
        return self.ct.startswith("phantom:")


@dataclass(frozen=True)
class Manifest:
    path: str
    subjects: tuple[SubjectInput, ...]
    errors: tuple[InputError, ...]  # rows refused one by one


def demo_manifest_path() -> Path:
    return Path(str(resources.files("xspine_data").joinpath("recipes/demo.csv")))


def read_manifest(path: str | Path | None = None) -> Manifest:
    """Read and validate a manifest (``None`` or ``"demo"``: the embedded demo)."""
    path = demo_manifest_path() if path is None or str(path) == "demo" else Path(path)
    if not path.exists():
        raise ManifestError(f"Expected a manifest file. Got {path}, which does not exist.")
    try:
        if path.suffix.lower() == ".parquet":
            df = pd.read_parquet(path)
        else:
            df = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except Exception as e:  # pandas raises many types for a bad file
        raise ManifestError(f"{path}: cannot read the manifest ({type(e).__name__}: {e}).") from None
    df.columns = [str(c).strip() for c in df.columns]
    unknown = [c for c in df.columns if c not in REQUIRED + OPTIONAL]
    if unknown:
        raise ManifestError(
            f"{path}: unknown column(s) {unknown}. Expected {list(REQUIRED)} and optionally {list(OPTIONAL)}."
            + "".join(closest(c, REQUIRED + OPTIONAL) for c in unknown)
        )
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise ManifestError(f"{path}: missing column(s) {missing}. Expected {list(REQUIRED)}.")
    df = df.fillna("").astype(str)
    counts = df["subject"].str.strip().value_counts()
    base = path.parent
    subjects, errors = [], []
    for i, row in enumerate(df.to_dict("records")):
        sid = row["subject"].strip()
        try:
            subjects.append(_row(sid, row, i + 2, base, path, int(counts.get(sid, 0))))
        except InputError as e:
            errors.append(e)
    return Manifest(path=str(path), subjects=tuple(subjects), errors=tuple(errors))


def _row(sid: str, row: dict, line: int, base: Path, path: Path, count: int) -> SubjectInput:
    where = f"{path} line {line}"
    if not SAFE_ID.fullmatch(sid) or sid in (".", ".."):
        raise InputError("unsafe subject id: expected letters, digits, '.', '_', '-'", subject=sid, file=where)
    if count > 1:
        raise InputError(f"duplicate subject id ({count} rows)", subject=sid, file=where)
    ct, seg = row["ct"].strip(), row.get("seg", "").strip()
    label_map = row.get("label_map", "").strip() or "auto"
    if label_map not in LABEL_MAPS:
        raise InputError(f"expected label_map in {LABEL_MAPS}. Got {label_map!r} instead", subject=sid, file=where)
    if not ct:
        raise InputError("empty ct column", subject=sid, file=where)
    if ct.startswith("phantom:"):
        if seg:
            raise InputError("a phantom: ct takes no seg (the phantom makes its own masks)", subject=sid, file=where)
        seg_abs = None
    else:
        if not seg:
            raise InputError("empty seg column (a real CT needs its TotalSegmentator output)", subject=sid, file=where)
        ct, seg_abs = _resolve(base, ct), _resolve(base, seg)
    return SubjectInput(
        subject=sid,
        ct=ct,
        seg=seg_abs,
        dataset=row.get("dataset", "").strip() or "default",
        label_map=label_map,
        tags=row.get("tags", "").strip(),
        row=line,
    )


def _resolve(base: Path, p: str) -> str:
    q = Path(p).expanduser()
    return str(q if q.is_absolute() else (base / q).resolve())
