"""Keys and digests.

- A *key* names an artifact: sha256 of the canonical JSON of
  {stage, stage code version, params, inputs}. Inputs are other keys or
  digests of input files, never paths or mtimes.
- A *content digest* fingerprints what an object holds: sha256 over every
  array's path, dtype, shape and C-order bytes plus the canonical JSON of
  its attributes, so it does not depend on chunking or compression.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np


def canonical_json(obj: Any) -> str:
    """Deterministic JSON: sorted keys, no spaces, tuples as lists, floats by repr.

    NaN and infinities are refused (they have no canonical JSON form)."""
    return json.dumps(_plain(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return _plain(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"Expected finite numbers in canonical JSON. Got {obj!r} instead.")
    return obj


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def artifact_key(stage: str, version: str, params: dict, inputs: dict) -> str:
    """The content address of an artifact (64 hex characters)."""
    return sha256_text(canonical_json({"stage": stage, "version": version, "params": params, "inputs": inputs}))


def file_sha256(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


class DigestCache:
    """sha256 of input files, cached by (absolute path, size, mtime_ns).

    The cache only saves re-reading large CTs; keys are built from the
    digests, so a stale entry can only happen if a file changes without its
    size or mtime changing.
    """

    def __init__(self, entries: dict[str, list] | None = None):
        self.entries = dict(entries or {})
        self.dirty = False

    def digest(self, path: str | Path) -> str:
        p = Path(path).resolve()
        st = p.stat()
        stamp = [st.st_size, st.st_mtime_ns]
        hit = self.entries.get(str(p))
        if hit and hit[:2] == stamp:
            return hit[2]
        d = file_sha256(p)
        self.entries[str(p)] = stamp + [d]
        self.dirty = True
        return d

    def tree_digest(self, folder: str | Path, names: Iterable[str]) -> str:
        """Digest of the named files of a folder (name and content)."""
        folder = Path(folder)
        parts = {n: self.digest(folder / n) for n in sorted(names)}
        return sha256_text(canonical_json(parts))


def little_endian(arr) -> np.ndarray:
    """C-contiguous, little-endian copy or view (the byte order arrays are stored and hashed in)."""
    a = np.asarray(arr)
    return np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))


def array_digest_update(h: hashlib._Hash, name: str, arr: np.ndarray) -> None:
    a = little_endian(arr)
    h.update(canonical_json({"name": name, "dtype": a.dtype.str, "shape": list(a.shape)}).encode())
    h.update(memoryview(a).cast("B"))


def content_digest(arrays: Iterable[tuple[str, Any]], attrs: dict) -> str:
    """Digest of named arrays (any order: sorted here) and attributes.

    Arrays may be numpy arrays or lazy ones (zarr): each is read in turn."""
    h = hashlib.sha256()
    for name, arr in sorted(arrays, key=lambda t: t[0]):
        array_digest_update(h, name, np.asarray(arr[...]))
    h.update(canonical_json(attrs).encode())
    return h.hexdigest()
