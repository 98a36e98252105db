"""Content-addressed Zarr objects, Parquet manifests and build records.

Layout (the store contract, README "What a build does")::

    <root>/objects/<stage>/<key[:2]>/<key>.zarr   immutable
    <root>/manifests/<table>.parquet              written last, atomically
    <root>/builds/<utc-time>.json                 one record per build
    <root>/cache/file-digests.json                input-file digest cache

Publishing (``store.backends``): on a local filesystem an object is written under a temporary
name (``.tmp-<key>-<time>-<nonce>.zarr`` beside its final place) and renamed
into place; ``os.replace`` onto a new name is atomic, so a crash leaves at
most a temporary that ``gc`` removes and readers never see. On an object
store (s3://, memory://) there is no rename: each attempt writes its own
``<key>.<time>-<nonce>.zarr`` and then creates the ``<key>.zarr.complete``
marker naming it, by exclusive create (S3's If-None-Match), so exactly one
attempt wins; a loser deletes its own copy. Readers resolve an object
through its marker, so an object without one does not exist for them, and
a duplicated or late writer can never touch a published copy.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from ..errors import StoreError
from . import codecs
from .backends import MARKER, TMP_PREFIX, _owner, open_backend  # noqa: F401  (_owner: the lock owner record)
from .hashing import canonical_json, content_digest, little_endian

GRACE_S = 3600.0  # gc leaves younger unpublished writes alone: a stray task (a dead driver's) may still be writing


@dataclass(frozen=True)
class ObjectRef:
    stage: str
    key: str


class Store:
    """An artifact store rooted at a local path or an fsspec URL, above a ``backends.Backend``."""

    def __init__(self, root: str | os.PathLike):
        self.backend = open_backend(str(root))
        self.root, self.fs, self.base = self.backend.root, self.backend.fs, self.backend.base

    @property
    def address(self) -> str:
        """The root as workers reach it: an absolute path, or the URL."""
        return self.backend.address

    # ---------- paths ----------
    def _path(self, *parts: str) -> str:
        return self.backend.path(*parts)

    def _url(self, path: str) -> str:
        return self.backend.url(path)

    def object_path(self, stage: str, key: str) -> str:
        return self._path("objects", stage, key[:2], f"{key}.zarr")

    def exists(self) -> bool:
        return self.backend.exists(self._path("objects")) or self.backend.exists(self._path("manifests"))

    # ---------- objects ----------
    def has(self, stage: str, key: str) -> bool:
        return self.backend.published(self.object_path(stage, key))

    def _data_path(self, stage: str, key: str) -> str:
        """Where the published copy's data lives (on an object store: the attempt its marker names)."""
        if not self.has(stage, key):
            raise StoreError(f"Expected object {stage}/{key[:12]} in store {self.root}. It is missing or incomplete.")
        return self.backend.data_path(self.object_path(stage, key))

    def write_object(
        self, stage: str, key: str, arrays: dict[str, tuple[np.ndarray, tuple | None]], attrs: dict, meta: dict
    ) -> str:
        """Publish an object holding ``arrays`` (name -> (array, chunks) or
        (array, chunks, options) with options ``shards`` (zarr v3 sharding) and
        ``codec`` (a name of ``store.codecs``; default Blosc zstd)),
        user ``attrs`` and xspine ``meta``; returns its content digest.

        A key that already exists is never rewritten (its content is the
        same by construction); the existing digest is returned.
        """
        final = self.object_path(stage, key)
        attrs, meta = json.loads(canonical_json(attrs)), json.loads(canonical_json(meta))
        if self.has(stage, key):
            return self.read_meta(stage, key)["digest"]
        target = self.backend.attempt_path(final, key)
        try:
            root = zarr.open_group(self.backend.url(target), mode="w", zarr_format=3)
            for name in sorted(arrays):
                arr, chunks, *shards = arrays[name]
                arr = little_endian(arr)
                parent, _, leaf = name.rpartition("/")
                grp = root.require_group(parent) if parent else root
                opts = shards[0] if shards else {}
                z = grp.create_array(
                    leaf,
                    shape=arr.shape,
                    dtype=arr.dtype,
                    chunks=chunks or _default_chunks(arr),
                    shards=opts.get("shards"),
                    compressors=codecs.compressor(opts.get("codec", "default")),
                )
                if arr.size:
                    z[...] = arr
            meta = {**meta, "stage": stage, "key": key}
            digest = content_digest(((n, v[0]) for n, v in arrays.items()), {"attrs": attrs, "xspine": meta})
            root.attrs.update({**attrs, "xspine": {**meta, "digest": digest}})
        except BaseException:
            with contextlib.suppress(OSError):
                self.backend.rm_tree(target)
            raise
        if not self.backend.commit(final, target, digest):  # a concurrent writer published the same key first
            return self.read_meta(stage, key)["digest"]
        return digest

    def open_object(self, stage: str, key: str) -> zarr.Group:
        return zarr.open_group(self._url(self._data_path(stage, key)), mode="r")

    def read_meta(self, stage: str, key: str) -> dict:
        return dict(self.open_object(stage, key).attrs["xspine"])

    def _object_entries(self) -> Iterator[tuple[str, str, str]]:
        """(stage, name, path) of every entry under objects/<stage>/<prefix>/, sorted."""
        top = self._path("objects")
        if not self.backend.exists(top):
            return
        names = self.backend.names
        for stage in sorted(names(top)):
            for prefix in sorted(names(f"{top}/{stage}")):
                for name in sorted(names(f"{top}/{stage}/{prefix}")):
                    yield stage, name, f"{top}/{stage}/{prefix}/{name}"

    def iter_objects(self) -> Iterator[ObjectRef]:
        """Every published object (sorted by stage and key)."""
        for stage, name, _ in self._object_entries():
            key = self.backend.published_key(name, lambda k, s=stage: self.object_path(s, k))
            if key is not None:
                yield ObjectRef(stage, key)

    def iter_temporaries(self, grace_s: float = GRACE_S) -> Iterator[str]:
        """Leftovers of interrupted writes: unpublished copies (local temporaries, remote attempts
        no marker names), once older than ``grace_s`` (a younger one may still be being written by
        a stray task); temporaries of manifests and records."""
        now = time.time()
        for stage, name, path in self._object_entries():
            attempt = self.backend.attempt_of(name)
            if attempt is None:
                continue  # a published object, a marker, or nothing of ours
            key, started = attempt
            if self.has(stage, key) and self._data_path(stage, key) == path:
                continue  # the published copy (an object store's winning attempt)
            if now - started >= grace_s:
                yield path
        for d in ("manifests", "cache", "builds"):
            if self.backend.exists(self._path(d)):
                for name in self.backend.names(self._path(d)):
                    if name.startswith(TMP_PREFIX):
                        yield self._path(d, name)

    def verify_object(self, ref: ObjectRef) -> str | None:
        """None if the object's arrays and attrs still hash to its recorded digest, else why not."""
        try:
            root = self.open_object(ref.stage, ref.key)
            attrs = dict(root.attrs)
            meta = dict(attrs.pop("xspine"))
            recorded = meta.pop("digest")
            arrays = [(name, a) for name, a in root.members(max_depth=None) if isinstance(a, zarr.Array)]
            digest = content_digest(arrays, {"attrs": attrs, "xspine": meta})
        except Exception as e:  # any damage: unreadable chunk, broken metadata
            return f"unreadable ({type(e).__name__}: {str(e)[:200]})"
        if digest != recorded:
            return f"content digest {digest[:12]} differs from the recorded {recorded[:12]}"
        return None

    def remove(self, path: str) -> None:
        """Remove an object (unpublished first, so no reader sees it half deleted) or a leftover."""
        self.backend.unpublish(path)

    # ---------- tables ----------
    def table_path(self, name: str) -> str:
        return self._path("manifests", f"{name}.parquet")

    def write_table(self, name: str, table: pa.Table) -> None:
        """Write a manifest atomically (temp + rename locally)."""
        buf = io.BytesIO()
        pq.write_table(table, buf, compression="zstd")
        self._write_bytes(self.table_path(name), buf.getvalue())

    def read_table(self, name: str) -> pa.Table | None:
        p = self.table_path(name)
        if not self.backend.exists(p):
            return None
        with self.fs.open(p, "rb") as f:
            # use_threads=False: reading a Python file object on pyarrow's thread pool aborts the
            # interpreter at exit ("terminate called without an active exception", seen with
            # pyarrow 25 and 26 here); manifest tables are small, one thread reads them as fast
            return pq.read_table(f, use_threads=False)

    def table_names(self) -> list[str]:
        d = self._path("manifests")
        if not self.backend.exists(d):
            return []
        return sorted(
            n[: -len(".parquet")]
            for n in self.backend.names(d)
            if n.endswith(".parquet") and not n.startswith(TMP_PREFIX)
        )

    # ---------- build records, caches ----------
    @staticmethod
    def new_build_id() -> str:
        """UTC time to the microsecond: names a build record and sorts by time."""
        now = time.time()
        return time.strftime("%Y%m%dT%H%M%S", time.gmtime(now)) + f".{int(now % 1 * 1e6):06d}Z"

    def write_build_record(self, record: dict, build_id: str | None = None) -> str:
        build_id = build_id or self.new_build_id()
        path = self._path("builds", f"{build_id}.json")
        self._write_bytes(path, json.dumps({**record, "build_id": build_id}, indent=1, sort_keys=True).encode())
        return path

    def build_records(self) -> list[str]:
        d = self._path("builds")
        if not self.backend.exists(d):
            return []
        return sorted(
            self._path("builds", n)
            for n in self.backend.names(d)
            if n.endswith(".json") and not n.startswith(TMP_PREFIX)
        )

    def read_json(self, path: str) -> dict:
        with self.fs.open(path, "rb") as f:
            return json.load(f)

    def read_cache(self, name: str) -> dict:
        p = self._path("cache", f"{name}.json")
        try:
            return self.read_json(p) if self.backend.exists(p) else {}
        except (ValueError, OSError):
            return {}  # a damaged cache only costs re-hashing

    def write_cache(self, name: str, data: dict) -> None:
        self._write_bytes(self._path("cache", f"{name}.json"), json.dumps(data).encode())

    def _write_bytes(self, path: str, data: bytes) -> None:
        self.backend.write_bytes(path, data)  # atomic: a reader sees the old bytes or the new

    # ---------- lock ----------
    def lock(self, timeout_s: float = 0.0) -> contextlib.AbstractContextManager[None]:
        """Hold the store's build lock; a second build waits ``timeout_s``, then stops.

        Local stores lock ``<root>/build.lock`` (an OS file lock: it dies with
        its process). Object stores have no file locks: ``<root>/build.lock``
        is created with a conditional put (S3's If-None-Match), which only one
        writer wins, and removed when the build ends. A build that was killed
        leaves it behind: on the same host a dead owner's lock is taken over;
        otherwise the message names the owner and the object to remove."""
        return self.backend.lock(timeout_s)


def _default_chunks(arr: np.ndarray) -> tuple:
    """About 1-4 MB chunks: cubes for volumes, row blocks for tables of points."""
    if arr.ndim == 3:
        return tuple(min(s, 96) for s in arr.shape)
    if arr.ndim >= 1:
        rows = max(1, (1 << 20) // max(1, arr[:1].nbytes))
        return (min(arr.shape[0], rows) or 1,) + tuple(arr.shape[1:])
    return ()
