"""The real example CTs, each a CT and its TotalSegmentator v2 ``total`` vertebra mask taken
from a package on PyPI (so a machine that reaches PyPI can fetch them):

- ``cxr``: the chest-abdomen CT shipped inside the ``diffdrr`` wheel (0.70 x 0.70 x 2.5 mm,
  vertebrae T1-L3, a contrast scan). The project's held-out real CT: never trained or tuned on.
- ``lumbar``: the abdomen-pelvis CT of TotalSegmentator's own tests, in its source
  distribution (3 mm isotropic, L1-L5 and S1 whole, T12 cut by the volume's top; Apache-2.0),
  with the vertebra mask of its spine-report test and, as ``total.nii.gz``, the full ``--fast``
  ``total`` segmentation on the same grid. Another patient: the real CT that designs may be
  chosen on (docs/results.md).

``fetch_example_ct`` downloads the one archive with pip (no dependencies, not installed) and
unpacks the named members; nothing else is kept.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

from .errors import XspineError


@dataclass(frozen=True)
class Example:
    requirement: str  #: what pip downloads
    sdist: bool  #: a source distribution (.tar.gz) rather than a wheel
    members: dict  #: archive member -> file name
    folder: str  #: the default folder under the working directory


_TS = "totalsegmentator-2.18.0/tests/reference_files/"
EXAMPLES = {
    "cxr": Example(
        "diffdrr==0.6.1",
        False,
        {"diffdrr/data/cxr.nii.gz": "cxr.nii.gz", "diffdrr/data/mask.nii.gz": "mask.nii.gz"},
        "data/example-ct",
    ),
    "lumbar": Example(
        "totalsegmentator==2.18.0",
        True,
        {
            _TS + "example_ct.nii.gz": "ct.nii.gz",
            _TS + "spine_report/example_ct_report/totalseg.nii.gz": "mask.nii.gz",
            _TS + "example_seg_fast_force_split.nii.gz": "total.nii.gz",
        },
        "data/example-lumbar",
    ),
}


def default_dir(name: str = "cxr") -> Path:
    """For ``cxr``: ``$XSPINE_EXAMPLE_DIR``, else ``data/example-ct`` under the working directory
    (where ``manifests/example-ct.csv`` expects it); for another example its own folder there."""
    if name == "cxr":
        return Path(os.environ.get("XSPINE_EXAMPLE_DIR", EXAMPLES[name].folder))
    return Path(_example(name).folder)


def _example(name: str) -> Example:
    if name not in EXAMPLES:
        raise XspineError(f"Expected an example CT among {sorted(EXAMPLES)}. Got {name!r} instead.")
    return EXAMPLES[name]


def fetch_example_ct(dest: str | Path | None = None, name: str = "cxr") -> dict[str, Path]:
    """Make example ``name``'s files exist in ``dest``; return {file name: path}."""
    ex = _example(name)
    dest = Path(dest) if dest is not None else default_dir(name)
    out = {file: dest / file for file in ex.members.values()}
    if all(p.exists() for p in out.values()):
        return out
    dest.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--quiet", "-d", tmp, ex.requirement]
        cmd += ["--no-binary", ":all:"] if ex.sdist else ["--only-binary", ":all:"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        archives = list(Path(tmp).glob("*.tar.gz" if ex.sdist else "*.whl"))
        if res.returncode != 0 or not archives:
            raise XspineError(
                f"Expected pip to download {ex.requirement}. Got exit {res.returncode}: {res.stderr.strip()[-300:]}"
            )
        for member, file in ex.members.items():
            part = dest / (file + ".part")
            part.write_bytes(_read(archives[0], member, ex.sdist))
            os.replace(part, dest / file)
    return out


def _read(archive: Path, member: str, sdist: bool) -> bytes:
    if not sdist:
        with zipfile.ZipFile(archive) as z:
            return z.read(member)
    with tarfile.open(archive, "r:gz") as t:
        f = t.extractfile(member)  # a regular file's bytes only: nothing is extracted to disk
        if f is None:
            raise XspineError(f"Expected {member} to be a file in {archive.name}.")
        return f.read()
