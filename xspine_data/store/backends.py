"""Where a store's bytes live: a small backend protocol with capability flags, after zarr's
abstract store (``zarr.abc.store.Store``: ``supports_writes``, ``supports_listing``...).

``Store`` (``store.objects``) is written once, above this protocol. What differs between a
local file system and an object store is here, and only here:

- publishing an object: a local file system writes a temporary and renames it into place
  (``atomic_rename``); an object store has no rename, so each attempt writes its own copy and
  then creates a marker naming it, by exclusive create (``exclusive_create``: S3's
  If-None-Match), which exactly one attempt wins;
- atomic small writes (manifests, records): temporary + fsync + rename, or one PUT;
- the build lock: an OS file lock that dies with its process (``file_locks``), or a lock
  object created by exclusive create and taken over on this host when its owner died;
- listings: an object store's cached listing may be stale (other processes write there).

``open_backend(root)`` picks one from the root: a path or ``file://`` URL is ``LocalFS``;
``s3://``, ``s3a://`` and ``memory://`` are ``ObjectFS``; anything else is refused, since
publishing and the lock need an atomic exclusive create.
"""

from __future__ import annotations

import contextlib
import inspect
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
from typing import Protocol

import fsspec
from filelock import FileLock, Timeout

from ..errors import StoreError, StoreLockedError
from .hashing import sha256_text

TMP_PREFIX = ".tmp-"
MARKER = ".complete"
# object stores whose fsspec create is atomic: S3's conditional put (If-None-Match; AWS S3 and
# compatible servers that honour it) and the in-process memory store
EXCLUSIVE_CREATE = {"s3", "s3a", "memory"}
_LOCAL_TMP = re.compile(r"^\.tmp-([0-9a-f]{64})-(\d+)-[0-9a-f]{8}\.zarr$")
_REMOTE_COPY = re.compile(r"^([0-9a-f]{64})\.(\d+)-[0-9a-f]{8}\.zarr$")


class Backend(Protocol):
    """What ``Store`` needs of where its bytes live (paths are the file system's, without protocol)."""

    root: str  # as given (a path or URL)
    base: str  # the root as a path of ``fs``
    fs: fsspec.AbstractFileSystem
    atomic_rename: bool  # publish by renaming a temporary into place
    exclusive_create: bool  # create a file only if it is absent, atomically
    file_locks: bool  # OS file locks that die with their process

    @property
    def address(self) -> str:
        """The root as workers on other hosts or in other folders reach it."""

    def path(self, *parts: str) -> str: ...
    def url(self, path: str) -> str: ...
    def exists(self, path: str) -> bool: ...
    def names(self, path: str) -> list[str]: ...
    def write_bytes(self, path: str, data: bytes) -> None: ...
    def rm_tree(self, path: str) -> None: ...
    def attempt_path(self, final: str, key: str) -> str: ...
    def published(self, final: str) -> bool: ...
    def data_path(self, final: str) -> str: ...
    def commit(self, final: str, target: str, digest: str) -> bool: ...
    def published_key(self, name: str, final_of) -> str | None: ...
    def attempt_of(self, name: str) -> tuple[str, int] | None: ...
    def unpublish(self, path: str) -> None: ...
    def lock(self, timeout_s: float) -> contextlib.AbstractContextManager: ...


def open_backend(root: str) -> LocalFS | ObjectFS:
    root = str(root).rstrip("/") or "/"
    try:
        fs, base = fsspec.core.url_to_fs(root)
    except (ValueError, ImportError) as e:
        raise StoreError(f"Expected a local path or an fsspec URL for the store. Got {root!r} ({e}).") from None
    protocols = set(fs.protocol if isinstance(fs.protocol, tuple) else (fs.protocol,))
    if "file" in protocols:
        return LocalFS(root, fs, base)
    if not protocols & EXCLUSIVE_CREATE:
        raise StoreError(
            f"Store {root}: {'/'.join(sorted(protocols))}:// has no atomic exclusive create, "
            "which publishing and the build lock need. Use a local path, a shared file system, "
            f"or one of {', '.join(sorted(EXCLUSIVE_CREATE))}://."
        )
    if "mode" not in inspect.signature(getattr(type(fs), "_pipe_file", type(fs).pipe_file)).parameters:
        raise StoreError(
            f"Store {root} needs exclusive create (pipe_file mode='create'): "
            "upgrade fsspec and s3fs to 2024.12 or later."
        )
    return ObjectFS(root, fs, base)


class _Paths:
    def __init__(self, root: str, fs, base: str):
        self.root, self.fs, self.base = root, fs, base

    def path(self, *parts: str) -> str:
        return "/".join([self.base.rstrip("/"), *parts])


class LocalFS(_Paths):
    """A local (or shared, POSIX) file system: publish by rename, lock with an OS file lock."""

    atomic_rename, exclusive_create, file_locks = True, True, True

    def __init__(self, root: str, fs, base: str):
        super().__init__(root, fs, os.path.abspath(base))
        if os.path.exists(self.base) and not os.path.isdir(self.base):
            raise StoreError(f"Expected a folder for the store. Got {self.base}, which is a file.")

    @property
    def address(self) -> str:
        return self.base  # absolute: workers need not share the driver's cwd

    def url(self, path: str) -> str:
        return path

    def exists(self, path: str) -> bool:
        return os.path.exists(path)

    def names(self, path: str) -> list[str]:
        return sorted(os.listdir(path))

    def write_bytes(self, path: str, data: bytes) -> None:
        """Temporary + fsync + rename: a reader sees the old bytes or the new, never a mix."""
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{os.path.dirname(path)}/{TMP_PREFIX}{uuid.uuid4().hex[:8]}-{os.path.basename(path)}"
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def rm_tree(self, path: str) -> None:
        shutil.rmtree(path, ignore_errors=True)

    # ---------- publishing: a temporary renamed into place ----------
    def attempt_path(self, final: str, key: str) -> str:
        os.makedirs(os.path.dirname(final), exist_ok=True)
        return f"{os.path.dirname(final)}/{TMP_PREFIX}{key}-{int(time.time())}-{uuid.uuid4().hex[:8]}.zarr"

    def published(self, final: str) -> bool:
        return os.path.exists(os.path.join(final, "zarr.json"))

    def data_path(self, final: str) -> str:
        return final

    def commit(self, final: str, target: str, digest: str) -> bool:
        """Rename ``target`` into place (atomic); False if a concurrent writer published it first."""
        try:
            os.replace(target, final)
        except OSError:
            shutil.rmtree(target, ignore_errors=True)  # a concurrent writer published the same key
            if not self.published(final):
                raise
            return False
        return True

    def published_key(self, name: str, final_of) -> str | None:
        if name.endswith(".zarr") and not name.startswith(TMP_PREFIX):
            key = name[: -len(".zarr")]
            return key if self.published(final_of(key)) else None
        return None

    def attempt_of(self, name: str) -> tuple[str, int] | None:
        m = _LOCAL_TMP.match(name)
        return (m.group(1), int(m.group(2))) if m else None

    def unpublish(self, path: str) -> None:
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

    # ---------- the build lock ----------
    def lock(self, timeout_s: float):
        return self._local_lock(timeout_s)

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


class ObjectFS(_Paths):
    """An object store (S3, memory): publish by an exclusive-create marker, lock with a lock object."""

    atomic_rename, exclusive_create, file_locks = False, True, False

    @property
    def address(self) -> str:
        return self.root

    def url(self, path: str) -> str:
        return self.fs.unstrip_protocol(path)

    def exists(self, path: str) -> bool:
        self.fs.invalidate_cache(path)  # other processes write here: a cached listing may be stale
        return self.fs.exists(path)

    def names(self, path: str) -> list[str]:
        return _names(self.fs, path)

    def write_bytes(self, path: str, data: bytes) -> None:
        self.fs.pipe(path, data)  # one PUT: atomic

    def rm_tree(self, path: str) -> None:
        if self.exists(path):
            self.fs.rm(path, recursive=True)

    # ---------- publishing: an attempt's own copy and the marker naming the winner ----------
    def attempt_path(self, final: str, key: str) -> str:
        return f"{os.path.dirname(final)}/{key}.{int(time.time())}-{uuid.uuid4().hex[:8]}.zarr"

    def published(self, final: str) -> bool:
        return self.exists(final + MARKER)

    def data_path(self, final: str) -> str:
        try:
            marker = json.loads(self.fs.cat_file(final + MARKER))
        except FileNotFoundError:
            raise StoreError(f"Expected object {final} in store {self.root}. It is missing or incomplete.") from None
        return f"{os.path.dirname(final)}/{marker['attempt']}"

    def commit(self, final: str, target: str, digest: str) -> bool:
        """Create the marker naming ``target``; False (and ``target`` removed) if another attempt won."""
        if not self.exists(f"{target}/zarr.json"):  # gc took it (a writer slower than the grace): publish nothing
            raise StoreError(f"Copy {self.url(target)} vanished before it was published (removed by gc?).")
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
            self.rm_tree(target)
            raise StoreError(f"Could not publish {self.url(final)}: its marker was not created.") from None
        if winner != os.path.basename(target):  # a concurrent writer published the same key (same content) first
            self.rm_tree(target)
            return False
        return True

    def published_key(self, name: str, final_of) -> str | None:
        return name[: -len(".zarr" + MARKER)] if name.endswith(".zarr" + MARKER) else None

    def attempt_of(self, name: str) -> tuple[str, int] | None:
        m = _REMOTE_COPY.match(name)
        return (m.group(1), int(m.group(2))) if m else None

    def unpublish(self, path: str) -> None:
        if self.exists(path + MARKER):  # a published object: unpublish first, then delete its copy
            data = f"{os.path.dirname(path)}/{json.loads(self.fs.cat_file(path + MARKER))['attempt']}"
            self.fs.rm_file(path + MARKER)
            self.rm_tree(data)
        else:
            self.rm_tree(path)

    # ---------- the build lock ----------
    def lock(self, timeout_s: float):
        return self._object_lock(timeout_s)

    @contextlib.contextmanager
    def _object_lock(self, timeout_s: float) -> Iterator[None]:
        path = self.path("build.lock")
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
                    f"if that build is gone, remove {self.url(path)}.",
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
                            f"could not release the build lock {self.url(path)}: remove it by hand", stacklevel=2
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
