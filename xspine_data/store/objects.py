"""Content-addressed Zarr objects, Parquet manifests and build records.

Layout (the store contract, README "What a build does")::

    <root>/objects/<stage>/<key[:2]>/<key>.zarr   immutable
    <root>/manifests/<table>.parquet              written last, atomically
    <root>/builds/<utc-time>.json                 one record per build
    <root>/cache/file-digests.json                input-file digest cache

Publishing: on a local filesystem an object is written under a temporary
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
import inspect
import io
import json
import os
import re
import shutil
import socket
import tempfile
import time
import uuid
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import fsspec
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from filelock import FileLock, Timeout

from ..errors import StoreError, StoreLockedError
from .hashing import canonical_json, content_digest, little_endian, sha256_text

COMPRESSOR = zarr.codecs.BloscCodec(cname="zstd", clevel=5, shuffle="bitshuffle")
TMP_PREFIX = ".tmp-"
MARKER = ".complete"
# object stores whose fsspec create is atomic: S3's conditional put (If-None-Match; AWS S3 and
# compatible servers that honour it) and the in-process memory store
EXCLUSIVE_CREATE = {"s3", "s3a", "memory"}
_LOCAL_TMP = re.compile(r"^\.tmp-([0-9a-f]{64})-(\d+)-[0-9a-f]{8}\.zarr$")
_REMOTE_COPY = re.compile(r"^([0-9a-f]{64})\.(\d+)-[0-9a-f]{8}\.zarr$")
GRACE_S = 3600.0  # gc leaves younger unpublished writes alone: a stray task (a dead driver's) may still be writing


@dataclass(frozen=True)
class ObjectRef:
    stage: str
    key: str


class Store:
    """An artifact store rooted at a local path or an fsspec URL."""

    def __init__(self, root: str | os.PathLike):
        self.root = str(root).rstrip("/") or "/"
        try:
            self.fs, self.base = fsspec.core.url_to_fs(self.root)
        except (ValueError, ImportError) as e:
            raise StoreError(
                f"Expected a local path or an fsspec URL for the store. Got {self.root!r} ({e})."
            ) from None
        self.local = "file" in (self.fs.protocol if isinstance(self.fs.protocol, tuple) else (self.fs.protocol,))
        if not self.local:
            protocols = set(self.fs.protocol if isinstance(self.fs.protocol, tuple) else (self.fs.protocol,))
            if not protocols & EXCLUSIVE_CREATE:
                raise StoreError(
                    f"Store {self.root}: {'/'.join(sorted(protocols))}:// has no atomic exclusive create, "
                    "which publishing and the build lock need. Use a local path, a shared file system, "
                    f"or one of {', '.join(sorted(EXCLUSIVE_CREATE))}://."
                )
            if (
                "mode"
                not in inspect.signature(getattr(type(self.fs), "_pipe_file", type(self.fs).pipe_file)).parameters
            ):
                raise StoreError(
                    f"Store {self.root} needs exclusive create (pipe_file mode='create'): "
                    "upgrade fsspec and s3fs to 2024.12 or later."
                )
        if self.local:
            self.base = os.path.abspath(self.base)
            if os.path.exists(self.base) and not os.path.isdir(self.base):
                raise StoreError(f"Expected a folder for the store. Got {self.base}, which is a file.")

    # ---------- paths ----------
    def _path(self, *parts: str) -> str:
        return "/".join([self.base.rstrip("/"), *parts])

    def _url(self, path: str) -> str:
        return path if self.local else self.fs.unstrip_protocol(path)

    def object_path(self, stage: str, key: str) -> str:
        return self._path("objects", stage, key[:2], f"{key}.zarr")

    def exists(self) -> bool:
        return self._exists(self._path("objects")) or self._exists(self._path("manifests"))

    def _exists(self, path: str) -> bool:
        if not self.local:
            self.fs.invalidate_cache(path)  # other processes write here: a cached listing may be stale
        return self.fs.exists(path)

    # ---------- objects ----------
    def has(self, stage: str, key: str) -> bool:
        p = self.object_path(stage, key)
        if self.local:
            return os.path.exists(os.path.join(p, "zarr.json"))
        return self._exists(p + MARKER)

    def _data_path(self, stage: str, key: str) -> str:
        """Where the published copy's data lives (remote: the attempt its marker names)."""
        final = self.object_path(stage, key)
        if self.local:
            return final
        try:
            marker = json.loads(self.fs.cat_file(final + MARKER))
        except FileNotFoundError:
            raise StoreError(
                f"Expected object {stage}/{key[:12]} in store {self.root}. It is missing or incomplete."
            ) from None
        return f"{os.path.dirname(final)}/{marker['attempt']}"

    def write_object(
        self, stage: str, key: str, arrays: dict[str, tuple[np.ndarray, tuple | None]], attrs: dict, meta: dict
    ) -> str:
        """Publish an object holding ``arrays`` (name -> (array, chunks) or
        (array, chunks, options) with options ``shards`` (zarr v3 sharding) and
        ``compressor`` (instead of the default Blosc zstd)),
        user ``attrs`` and xspine ``meta``; returns its content digest.

        A key that already exists is never rewritten (its content is the
        same by construction); the existing digest is returned.
        """
        final = self.object_path(stage, key)
        attrs, meta = json.loads(canonical_json(attrs)), json.loads(canonical_json(meta))
        if self.has(stage, key):
            return self.read_meta(stage, key)["digest"]
        attempt = f"{int(time.time())}-{uuid.uuid4().hex[:8]}"
        target = f"{os.path.dirname(final)}/" + (
            f"{TMP_PREFIX}{key}-{attempt}.zarr" if self.local else f"{key}.{attempt}.zarr"
        )
        if self.local:
            os.makedirs(os.path.dirname(final), exist_ok=True)
        try:
            root = zarr.open_group(self._url(target), mode="w", zarr_format=3)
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
                    compressors=opts.get("compressor", COMPRESSOR),
                )
                if arr.size:
                    z[...] = arr
            meta = {**meta, "stage": stage, "key": key}
            digest = content_digest(((n, v[0]) for n, v in arrays.items()), {"attrs": attrs, "xspine": meta})
            root.attrs.update({**attrs, "xspine": {**meta, "digest": digest}})
        except BaseException:
            with contextlib.suppress(OSError):
                self._rm_tree(target)
            raise
        if self.local:
            try:
                os.replace(target, final)
            except OSError:
                shutil.rmtree(target, ignore_errors=True)  # a concurrent writer published the same key
                if not self.has(stage, key):
                    raise
        else:
            if not self._exists(f"{target}/zarr.json"):  # gc took it (a writer slower than the grace): publish nothing
                raise StoreError(
                    f"Copy {self._url(target)} of {stage}/{key[:12]} vanished before it was published (removed by gc?)."
                )
            marker = json.dumps({"attempt": os.path.basename(target), "digest": digest}).encode()
            try:
                self.fs.pipe_file(final + MARKER, marker, mode="create")
            except OSError:  # exists (FileExistsError), or a conflict or transient failure
                pass
            # read the marker back, whatever the create said: a retried request of our own
            # create is refused as "exists", and then the marker names our copy
            try:
                self.fs.invalidate_cache(final + MARKER)
                winner = json.loads(self.fs.cat_file(final + MARKER))["attempt"]
            except (OSError, ValueError, KeyError):
                self._rm_tree(target)
                raise StoreError(
                    f"Could not publish {stage}/{key[:12]} in {self.root}: its marker was not created."
                ) from None
            if winner != os.path.basename(target):  # a concurrent writer published the same key (same content) first
                self._rm_tree(target)
                return self.read_meta(stage, key)["digest"]
        return digest

    def _rm_tree(self, path: str) -> None:
        if self.local:
            shutil.rmtree(path, ignore_errors=True)
        elif self._exists(path):
            self.fs.rm(path, recursive=True)

    def open_object(self, stage: str, key: str) -> zarr.Group:
        if not self.has(stage, key):
            raise StoreError(f"Expected object {stage}/{key[:12]} in store {self.root}. It is missing or incomplete.")
        return zarr.open_group(self._url(self._data_path(stage, key)), mode="r")

    def read_meta(self, stage: str, key: str) -> dict:
        return dict(self.open_object(stage, key).attrs["xspine"])

    def _object_entries(self) -> Iterator[tuple[str, str, str]]:
        """(stage, name, path) of every entry under objects/<stage>/<prefix>/, sorted."""
        top = self._path("objects")
        if not self._exists(top):
            return
        for stage in sorted(_names(self.fs, top)):
            for prefix in sorted(_names(self.fs, f"{top}/{stage}")):
                for name in sorted(_names(self.fs, f"{top}/{stage}/{prefix}")):
                    yield stage, name, f"{top}/{stage}/{prefix}/{name}"

    def iter_objects(self) -> Iterator[ObjectRef]:
        """Every published object (sorted by stage and key)."""
        for stage, name, _ in self._object_entries():
            if (
                self.local
                and name.endswith(".zarr")
                and not name.startswith(TMP_PREFIX)
                and self.has(stage, name[: -len(".zarr")])
            ):
                yield ObjectRef(stage, name[: -len(".zarr")])
            elif not self.local and name.endswith(".zarr" + MARKER):
                yield ObjectRef(stage, name[: -len(".zarr" + MARKER)])

    def iter_temporaries(self, grace_s: float = GRACE_S) -> Iterator[str]:
        """Leftovers of interrupted writes: local temporaries, and remote attempts
        no marker names, once older than ``grace_s`` (a younger one may still be
        being written by a stray task); temporaries of manifests and records."""
        now = time.time()
        for stage, name, path in self._object_entries():
            m = (_LOCAL_TMP if self.local else _REMOTE_COPY).match(name)
            if m is None:
                continue  # a published object, a marker, or nothing of ours
            key, started = m.group(1), int(m.group(2))
            if not self.local and self.has(stage, key) and self._data_path(stage, key) == path:
                continue  # the published copy
            if now - started >= grace_s:
                yield path
        for d in ("manifests", "cache", "builds"):
            if self._exists(self._path(d)):
                for name in _names(self.fs, self._path(d)):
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
        if self.local:
            name = os.path.basename(path)
            if os.path.isdir(path) and re.fullmatch(r"[0-9a-f]{64}\.zarr", name):
                # out of its place first (atomic), so no reader or writer sees it half deleted; as a
                # temporary dated 0, gc finishes the job if this is interrupted
                doomed = f"{os.path.dirname(path)}/{TMP_PREFIX}{name[: -len('.zarr')]}-0-{uuid.uuid4().hex[:8]}.zarr"
                os.replace(path, doomed)
                shutil.rmtree(doomed, ignore_errors=True)
            elif os.path.isdir(path):
                shutil.rmtree(path, ignore_errors=True)
            elif os.path.exists(path):
                os.remove(path)
        elif self._exists(path + MARKER):  # a published object: unpublish first, then delete its copy
            data = f"{os.path.dirname(path)}/{json.loads(self.fs.cat_file(path + MARKER))['attempt']}"
            self.fs.rm_file(path + MARKER)
            self._rm_tree(data)
        else:
            self._rm_tree(path)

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
        if not self._exists(p):
            return None
        with self.fs.open(p, "rb") as f:
            return pq.read_table(f)

    def table_names(self) -> list[str]:
        d = self._path("manifests")
        if not self._exists(d):
            return []
        return sorted(
            n[: -len(".parquet")] for n in _names(self.fs, d) if n.endswith(".parquet") and not n.startswith(TMP_PREFIX)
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
        if not self._exists(d):
            return []
        return sorted(
            self._path("builds", n) for n in _names(self.fs, d) if n.endswith(".json") and not n.startswith(TMP_PREFIX)
        )

    def read_json(self, path: str) -> dict:
        with self.fs.open(path, "rb") as f:
            return json.load(f)

    def read_cache(self, name: str) -> dict:
        p = self._path("cache", f"{name}.json")
        try:
            return self.read_json(p) if self._exists(p) else {}
        except (ValueError, OSError):
            return {}  # a damaged cache only costs re-hashing

    def write_cache(self, name: str, data: dict) -> None:
        self._write_bytes(self._path("cache", f"{name}.json"), json.dumps(data).encode())

    def _write_bytes(self, path: str, data: bytes) -> None:
        if self.local:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            tmp = f"{os.path.dirname(path)}/{TMP_PREFIX}{uuid.uuid4().hex[:8]}-{os.path.basename(path)}"
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        else:
            self.fs.pipe(path, data)

    # ---------- lock ----------
    @contextlib.contextmanager
    def lock(self, timeout_s: float = 0.0) -> Iterator[None]:
        """Hold the store's build lock; a second build waits ``timeout_s``, then stops.

        Local stores lock ``<root>/build.lock`` (an OS file lock: it dies with
        its process). Object stores have no file locks: ``<root>/build.lock``
        is created with a conditional put (S3's If-None-Match), which only one
        writer wins, and removed when the build ends. A build that was killed
        leaves it behind: on the same host a dead owner's lock is taken over;
        otherwise the message names the owner and the object to remove."""
        with self._local_lock(timeout_s) if self.local else self._object_lock(timeout_s):
            yield

    @contextlib.contextmanager
    def _local_lock(self, timeout_s: float) -> Iterator[None]:
        os.makedirs(self.base, exist_ok=True)
        lock_path = os.path.join(self.base, "build.lock")
        owner = lock_path + ".owner"
        lock = FileLock(lock_path)
        try:
            lock.acquire(timeout=timeout_s)
        except Timeout:
            info = {}
            with contextlib.suppress(OSError, ValueError):
                info = json.load(open(owner))
            raise StoreLockedError(
                f"Store {self.root} is locked{_by(info)}. "
                "Wait for that build, or give a wait in seconds to queue behind it.",
                option="wait",
            ) from None
        try:
            with open(owner, "w") as f:
                json.dump(_owner(), f)
            yield
        finally:
            with contextlib.suppress(OSError):
                os.remove(owner)
            lock.release()

    @contextlib.contextmanager
    def _object_lock(self, timeout_s: float) -> Iterator[None]:
        path = self._path("build.lock")
        me = _owner()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.fs.pipe_file(path, json.dumps(me).encode(), mode="create")
            except FileExistsError:
                pass  # held, or our own create went through and a retried request was refused: read it
            except OSError as e:
                # S3 answers racing conditional puts with 409 ConditionalRequestConflict: wait
                if "onflict" not in str(e):
                    raise
            info = self._lock_owner(path, retries=3)
            if info is None:
                continue  # gone (released meanwhile): try again at once
            if info.get("token") == me["token"]:  # ours (read back: a backend must not have let two creates win)
                break
            if _same_machine(info, me) and info.get("pid") and not _alive(info["pid"]):
                self._take_over(path, info)
                continue
            if time.monotonic() >= deadline:  # held (also by an owner we cannot read: never spin on it)
                raise StoreLockedError(
                    f"Store {self.root} is locked{_by(info)}. "
                    "Wait for that build, or give a wait in seconds to queue behind it; "
                    f"if that build is gone, remove {self._url(path)}.",
                    option="wait",
                ) from None
            time.sleep(min(0.5, max(0.0, deadline - time.monotonic())))
        try:
            yield
        finally:
            for attempt in range(4):  # a lock left behind blocks every other host: retry a transient failure
                try:
                    self.fs.invalidate_cache(path)
                    if json.loads(self.fs.cat_file(path)).get("token") == me["token"]:
                        self.fs.rm_file(path)
                    break
                except FileNotFoundError:
                    break
                except (OSError, ValueError):
                    if attempt == 3:
                        warnings.warn(
                            f"could not release the build lock {self._url(path)}: remove it by hand", stacklevel=2
                        )
                    time.sleep(0.2 * (attempt + 1))

    def _lock_owner(self, path: str, retries: int = 0) -> dict | None:
        """The lock's owner record; None if there is no lock, {} if it cannot be read."""
        for attempt in range(retries + 1):
            try:
                self.fs.invalidate_cache(path)
                return json.loads(self.fs.cat_file(path))
            except FileNotFoundError:
                return None
            except (OSError, ValueError):
                if attempt < retries:
                    time.sleep(0.1)
        return {}

    def _take_over(self, path: str, dead: dict) -> None:
        """Remove a lock whose owner died on this host. Builds on this host
        serialise the check and the removal with a host-local file lock, so
        two of them cannot both remove it (and one the other's new lock)."""
        local = os.path.join(tempfile.gettempdir(), f"xspine-takeover-{sha256_text(self.root)[:16]}.lock")
        with FileLock(local):
            if (self._lock_owner(path) or {}).get("token") == dead.get(
                "token"
            ):  # else taken over or released meanwhile
                self.fs.rm_file(path)


def _owner() -> dict:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "pid_namespace": _pid_namespace(),
        "boot_id": _boot_id(),
        "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "token": uuid.uuid4().hex,
    }


def _pid_namespace() -> str:
    try:
        return os.readlink("/proc/self/ns/pid")  # containers sharing a host name need not share pids
    except OSError:
        return ""


def _boot_id() -> str:
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            return f.read().strip()  # tells apart machines that share a host name (cloned VMs)
    except OSError:
        return ""


def _same_machine(info: dict, me: dict) -> bool:
    """Whether a lock owner's pid can be checked from here (same host name, boot and pid namespace)."""
    return all(info.get(k, "") == me[k] for k in ("host", "boot_id", "pid_namespace"))


def _by(info: dict) -> str:
    return (
        f" by pid {info['pid']} on {info['host']} since {info['since']}"
        if {"pid", "host", "since"} <= set(info)
        else ""
    )


def _alive(pid: int) -> bool:
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def _names(fs, path: str) -> list[str]:
    # other processes (workers) write here: a remote file system's cached listing may be stale
    fs.invalidate_cache(path)
    return [e.rstrip("/").rsplit("/", 1)[-1] for e in fs.ls(path, detail=False)]


def _default_chunks(arr: np.ndarray) -> tuple:
    """About 1-4 MB chunks: cubes for volumes, row blocks for tables of points."""
    if arr.ndim == 3:
        return tuple(min(s, 96) for s in arr.shape)
    if arr.ndim >= 1:
        rows = max(1, (1 << 20) // max(1, arr[:1].nbytes))
        return (min(arr.shape[0], rows) or 1,) + tuple(arr.shape[1:])
    return ()
