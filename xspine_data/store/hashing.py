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
import zlib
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
    """sha256 of a file's bytes. A ``.gz`` file is also checked whole in the same pass: every
    member's CRC-32 and length (``CorruptFile`` if they fail or the stream ends early).

    Readers such as nibabel stop inflating once they have the image, before the
    trailer that holds the CRC, so without this a corrupted block of a
    ``.nii.gz`` could be read as wrong voxels without any error."""
    h = hashlib.sha256()
    gz = _GzipCheck(path) if str(path).endswith(".gz") else None
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
            if gz:
                gz.feed(block)
    if gz:
        gz.finish()
    return h.hexdigest()


class CorruptFile(ValueError):
    """An input file whose own integrity check fails (a gzip CRC or length)."""

    def __init__(self, message: str, path):
        super().__init__(message)
        self.path = str(path)


class _GzipCheck:
    """Inflates a gzip stream block by block, only to check it (zlib checks each member's CRC-32 and length)."""

    def __init__(self, path):
        self.path = path
        self.inflate = zlib.decompressobj(16 + zlib.MAX_WBITS)
        self.members = 0  # complete members seen
        self.open = False  # bytes fed to a member whose end is not yet seen

    def feed(self, block: bytes) -> None:
        try:
            while block:
                self.open = True
                self.inflate.decompress(block, 1 << 16)
                while self.inflate.unconsumed_tail and not self.inflate.eof:  # bounded memory, output dropped
                    self.inflate.decompress(self.inflate.unconsumed_tail, 1 << 16)
                if not self.inflate.eof:
                    return
                self.members, self.open = self.members + 1, False  # its CRC and length were right
                block = self.inflate.unused_data  # another member may follow
                self.inflate = zlib.decompressobj(16 + zlib.MAX_WBITS)
        except zlib.error as e:
            raise CorruptFile(f"gzip stream is corrupt ({e}): truncated or corrupt file", self.path) from None

    def finish(self) -> None:
        if self.open or self.members == 0:
            raise CorruptFile("gzip stream ends before its checksum: truncated or corrupt file", self.path)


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
