"""Export a store's episodes as a LeRobotDataset v3.0 folder (``xspine-data export --format lerobot``).

The layout is LeRobot's published v3.0 one, so that ``LeRobotDataset(root=D)``
or plain ``datasets`` + PyAV read it::

    meta/info.json                  codebase_version "v3.0", fps, features, splits, path templates
    meta/stats.json                 min, max, mean, std, count per feature (images: per channel, 0-1)
    meta/tasks.parquet              task text (the index) -> task_index
    meta/episodes/chunk-000/file-000.parquet
                                    one row per episode: episode_index, tasks, length, the data and
                                    video files and time spans that hold it, and xspine's subject,
                                    dataset, level, side, split, episode id and object key
    data/chunk-000/file-000.parquet action (11), observation.state (7), timestamp, frame_index,
                                    episode_index, index, task_index; one row per step
    videos/observation.images.<view>/chunk-000/file-000.mp4
                                    one stream per view (ap, lat, ap_crop, lat_crop)

Episodes are ordered train, val, test (each by id), so each split is one
range of episode indices, as ``info.json``'s ``splits`` ("0:40") want.

Frames: xspine's images are line integrals ``p = -ln(I/I0)`` stored as
uint16. Video is 8-bit, so they are tone-mapped with one window for the
whole export: ``gray = round(255 * min(p / p_max, 1))``, ``p_max`` the
99.9th percentile of the exported ``p`` (``window_percentile``; what lies
above, mostly the steel cannula, clips to white; 100 clips nothing);
``p_max``, the formula and the clipped share are in ``info.json``. Codec: H.264 (libx264), yuv420p, ``qp 0``
(lossless on the luma plane; the gray -> limited-range Y conversion of
yuv420p costs at most one gray level) or ``--codec av1`` (libsvtav1,
LeRobot's default, lossy). The loss against the Zarr originals is measured
by ``tests/test_lerobot.py`` and stated in docs/export.md.

State: ``observation.state`` is the cannula pose in world RAS+ mm: the tip
(x, y, z) and the rotation as a unit quaternion (qx, qy, qz, qw, scipy's
order, qw >= 0). Time: one frame per simulator step at ``fps`` (a
convention: steps have no clock).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from fractions import Fraction
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial.transform import Rotation

from ..dataset import Episodes
from ..errors import ConfigError, InputError
from ..motion import ACTION_NAMES
from ..store import Store

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200
#: a video (or data) file is closed after this many frames; the next episode starts a new one
FRAMES_PER_FILE = 20_000
CODECS = {
    "h264": ("libx264", "h264", {"qp": "0", "preset": "medium"}),
    "av1": ("libsvtav1", "av1", {"crf": "30", "preset": "8"}),
}
STATE_NAMES = ("x", "y", "z", "qx", "qy", "qz", "qw")
SPLIT_ORDER = ("train", "val", "test")
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"


def video_key(view: str) -> str:
    """``AP-crop`` -> ``observation.images.ap_crop``."""
    return "observation.images." + view.lower().replace("-", "_")


def task_text(side: str, level: str) -> str:
    return f"insert the cannula through the {side} pedicle of {level}"


def tone_map(p: np.ndarray, p_max: float) -> np.ndarray:
    """Line integrals -> 8-bit gray: ``round(255 * min(p / p_max, 1))``, halves rounded up (the stored
    line integrals are multiples of 1/4096, so exact halves occur; ``np.rint`` would round them to even)."""
    return np.floor(255.0 * np.clip(p / p_max, 0.0, 1.0) + 0.5).astype(np.uint8)


def state_of(poses: np.ndarray) -> np.ndarray:
    """(T, 4, 4) cannula poses -> (T, 7) tip + unit quaternion (qx, qy, qz, qw), qw >= 0."""
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    q = np.where(q[:, 3:4] < 0, -q, q)
    return np.c_[poses[:, :3, 3], q]


def check_out(out: str | Path, overwrite: bool) -> Path:
    """Refuse a non-empty output folder unless ``overwrite`` (before any work)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"Expected an output folder. Got {out}, which is a file.", option="out")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ConfigError(
            f"Expected an empty or new output folder. Got {out}, which holds files (pass --overwrite to replace it).",
            option="out",
        )
    return out


def export(
    store: Store | str,
    out: str | Path,
    splits: list[str] | None = None,
    *,
    fps: int = 10,
    codec: str = "h264",
    window_percentile: float = 99.9,
    overwrite: bool = False,
    on_episode=None,
) -> dict:
    """Write the episodes of ``splits`` (default all) of ``store`` to ``out`` as a LeRobotDataset v3.0.

    Written into a temporary folder beside ``out`` and renamed into place at the end, so a
    failure leaves ``out`` as it was. Returns the summary (episodes, frames, p_max, seconds)."""
    import av  # PyAV: FFmpeg's encoders

    out = check_out(out, overwrite)
    if codec not in CODECS:
        raise ConfigError(f"Expected a codec in {sorted(CODECS)}. Got {codec!r} instead.", option="codec")
    if not 50.0 <= float(window_percentile) <= 100.0:
        raise ConfigError(
            f"Expected a window percentile within 50-100. Got {window_percentile!r} instead.",
            option="window-percentile",
        )
    if not (isinstance(fps, int) and 1 <= fps <= 1000):
        raise ConfigError(f"Expected fps within 1-1000. Got {fps!r} instead.", option="fps")
    store = store if isinstance(store, Store) else Store(store)
    eps = Episodes(store)
    wanted = list(splits) if splits else list(SPLIT_ORDER)
    unknown = [s for s in wanted if s not in SPLIT_ORDER]
    if unknown:
        raise ConfigError(f"Expected splits among {list(SPLIT_ORDER)}. Got {unknown} instead.", option="split")
    rows = [eps.rows[i] for i in eps.ids]
    unsplit = [r["episode"] for r in rows if r["split"] not in SPLIT_ORDER]
    if unsplit:
        raise InputError(
            f"{len(unsplit)} episodes have no split (e.g. {unsplit[0]}): build the splits stage first",
            file=store.table_path("episodes"),
        )
    rows = sorted(
        (r for r in rows if r["split"] in wanted), key=lambda r: (SPLIT_ORDER.index(r["split"]), r["episode"])
    )
    if not rows:
        raise InputError(f"no episodes in the split(s) {wanted}", file=store.table_path("episodes"))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        summary = _write(av, eps, rows, tmp, fps, codec, window_percentile, on_episode)
        if out.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, trash / out.name)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def _write(
    av, eps: Episodes, rows: list[dict], root: Path, fps: int, codec: str, window_percentile: float, on_episode
) -> dict:
    first = eps.open(rows[0]["episode"])
    views = first.views
    height, width = first.image_shape
    if height % 2 or width % 2:
        raise InputError(f"expected even image sizes for yuv420p video. Got {width} x {height} instead")
    p_max, clipped = _window(eps, rows, window_percentile)
    tasks = sorted({task_text(r["side"], str(r["level"])) for r in rows})
    task_index = {t: i for i, t in enumerate(tasks)}
    encoder, codec_name, options = CODECS[codec]
    writers = {v: _VideoFiles(av, root, video_key(v), encoder, options, fps, width, height) for v in views}
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("action", "observation.state")}
    scalars: dict[str, list[np.ndarray]] = {k: [] for k in ("timestamp", "frame_index", "episode_index", "index")}
    scalars["task_index"] = []
    gray_sum, gray_sq, gray_min, gray_max = (
        np.zeros(len(views)),
        np.zeros(len(views)),
        [255] * len(views),
        [0] * len(views),
    )
    ep_rows, index, data_file, data_frames = [], 0, 0, 0
    for e, r in enumerate(rows):
        ep = eps.open(r["episode"])
        if ep.views != views or ep.image_shape != (height, width):
            raise InputError(f"episode {r['episode']}: views or image size differ from the first episode's")
        n = ep.steps
        if data_frames and data_frames + n > FRAMES_PER_FILE:
            data_file, data_frames = data_file + 1, 0
        spans = {}
        for t0 in range(0, n, 16):  # one image chunk at a time
            block = ep.images(t0, min(n, t0 + 16))  # (b, V, H, W)
            for vi, v in enumerate(views):
                gray = tone_map(block[:, vi], p_max)
                gray_sum[vi] += gray.sum(dtype=np.float64)
                gray_sq[vi] += np.square(gray, dtype=np.float64).sum()
                gray_min[vi], gray_max[vi] = min(gray_min[vi], int(gray.min())), max(gray_max[vi], int(gray.max()))
                span = writers[v].add(gray, first_of_episode=t0 == 0, episode_frames=n)
                spans.setdefault(v, span)
        columns["action"].append(ep.actions.astype(np.float32))
        columns["observation.state"].append(state_of(ep.poses).astype(np.float32))
        frames = np.arange(n)
        scalars["timestamp"].append((frames / fps).astype(np.float32))
        scalars["frame_index"].append(frames.astype(np.int64))
        scalars["episode_index"].append(np.full(n, e, np.int64))
        scalars["index"].append(np.arange(index, index + n, dtype=np.int64))
        scalars["task_index"].append(np.full(n, task_index[task_text(r["side"], str(r["level"]))], np.int64))
        row = {
            "episode_index": e,
            "tasks": [task_text(r["side"], str(r["level"]))],
            "length": n,
            "data/chunk_index": data_file // CHUNKS_SIZE,
            "data/file_index": data_file,
            "dataset_from_index": index,
            "dataset_to_index": index + n,
        }
        for v in views:
            chunk, file, start = spans[v]
            key = video_key(v)
            row[f"videos/{key}/chunk_index"] = chunk
            row[f"videos/{key}/file_index"] = file
            row[f"videos/{key}/from_timestamp"] = start / fps
            row[f"videos/{key}/to_timestamp"] = (start + n) / fps
        row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        row.update(
            {
                "subject": r["subject"],
                "dataset": r["dataset"],
                "level": str(r["level"]),
                "side": r["side"],
                "split": r["split"],
                "xspine_episode": r["episode"],
                "xspine_key": r["key"],
            }
        )
        ep_rows.append(row)
        index += n
        data_frames += n
        if on_episode:
            on_episode(r["episode"])
    for w in writers.values():
        w.close()
    _write_data(root, ep_rows, columns, scalars)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), _mkparent(root / EPISODES_PATH))
    pd.DataFrame({"task_index": list(range(len(tasks)))}, index=pd.Index(tasks, name="task")).to_parquet(
        root / "meta" / "tasks.parquet"
    )
    total = index
    stats = _stats(columns, scalars)
    for vi, v in enumerate(views):
        count = total * height * width
        mean = gray_sum[vi] / count / 255.0
        std = float(np.sqrt(max(gray_sq[vi] / count / 255.0**2 - mean**2, 0.0)))
        stats[video_key(v)] = {
            "min": [[[gray_min[vi] / 255.0]]] * 3,
            "max": [[[gray_max[vi] / 255.0]]] * 3,
            "mean": [[[mean]]] * 3,
            "std": [[[std]]] * 3,
            "count": [total],
        }
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=1))
    info = _info(rows, views, total, len(tasks), fps, codec_name, width, height, p_max, eps.store.root)
    info["xspine"]["tone_mapping"] = {
        "formula": "gray = round(255 * min(p / p_max, 1)), p = -ln(I/I0), in R = G = B",
        "p_max": p_max,
        "window_percentile": window_percentile,
        "clipped_share": clipped,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    return {
        "episodes": len(rows),
        "frames": total,
        "tasks": len(tasks),
        "codec": codec_name,
        "p_max": p_max,
        "clipped_share": clipped,
    }


def _window(eps: Episodes, rows: list[dict], percentile: float) -> tuple[float, float]:
    """The tone-mapping window ``p_max``: the ``percentile`` of the exported line integrals (exact, from a
    histogram of the stored uint16), and the share of pixels above it (they clip to white)."""
    counts = np.zeros(65536, np.int64)
    for r in rows:
        ep = eps.open(r["episode"])
        counts += np.bincount(ep.stored_images().ravel(), minlength=65536)
        scale = ep.scale
    cum = np.cumsum(counts)
    top = int(np.searchsorted(cum, percentile / 100.0 * cum[-1]))
    top = max(top, 1)
    return top / scale, float(cum[-1] - cum[top]) / float(cum[-1])


def _mkparent(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _write_data(root: Path, ep_rows: list[dict], columns: dict, scalars: dict) -> None:
    """One data file per ``data/file_index``, rows in index order."""
    action = np.concatenate(columns["action"])
    state = np.concatenate(columns["observation.state"])
    flat = {k: np.concatenate(v) for k, v in scalars.items()}
    for file in sorted({r["data/file_index"] for r in ep_rows}):
        eps_in = [r for r in ep_rows if r["data/file_index"] == file]
        lo, hi = eps_in[0]["dataset_from_index"], eps_in[-1]["dataset_to_index"]
        table = pa.table(
            {
                "action": pa.FixedSizeListArray.from_arrays(pa.array(action[lo:hi].ravel()), action.shape[1]),
                "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state[lo:hi].ravel()), state.shape[1]),
                **{k: pa.array(v[lo:hi]) for k, v in flat.items()},
            }
        )
        path = root / DATA_PATH.format(chunk_index=file // CHUNKS_SIZE, file_index=file)
        pq.write_table(table, _mkparent(path))


def _stats(columns: dict, scalars: dict) -> dict:
    out = {}
    for k, parts in {**columns, **scalars}.items():
        a = np.concatenate(parts).astype(np.float64)
        a = a.reshape(len(a), -1)
        out[k] = {
            "min": a.min(axis=0).tolist(),
            "max": a.max(axis=0).tolist(),
            "mean": a.mean(axis=0).tolist(),
            "std": a.std(axis=0).tolist(),
            "count": [len(a)],
        }
    return out


def _info(rows, views, total, n_tasks, fps, codec_name, width, height, p_max, store_root) -> dict:
    splits, start = {}, 0
    for s in SPLIT_ORDER:
        n = sum(r["split"] == s for r in rows)
        if n:
            splits[s] = f"{start}:{start + n}"
            start += n
    features = {
        "action": {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": list(ACTION_NAMES)},
        "observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": list(STATE_NAMES)},
    }
    for v in views:
        features[video_key(v)] = {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": height,
                "video.width": width,
                "video.codec": codec_name,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
                "xspine.view": v,
                "xspine.tone_mapping": "gray = round(255 * min(p / p_max, 1)), p = -ln(I/I0), in R = G = B",
                "xspine.p_max": p_max,
            },
        }
    for k in ("timestamp",):
        features[k] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        features[k] = {"dtype": "int64", "shape": [1], "names": None}
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "xspine-cannula",
        "total_episodes": len(rows),
        "total_frames": total,
        "total_tasks": n_tasks,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_MB,
        "fps": fps,
        "splits": splits,
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": features,
        "xspine": {
            "store": str(store_root),
            "state": "cannula tip (x, y, z) world RAS+ mm and rotation quaternion (qx, qy, qz, qw), qw >= 0",
            "action": "xspine_data.motion.ACTION_NAMES; action t takes the pose at t to the pose at t + 1",
            "time": "one frame per simulator step at fps (a convention: steps have no clock)",
        },
    }


class _VideoFiles:
    """One view's MP4 files: frames appended episode by episode, a new file after ``FRAMES_PER_FILE``."""

    def __init__(self, av, root: Path, key: str, encoder: str, options: dict, fps: int, width: int, height: int):
        self.av, self.root, self.key = av, root, key
        self.encoder, self.options, self.fps, self.width, self.height = encoder, options, fps, width, height
        self.file, self.frames, self.container, self.stream = -1, 0, None, None

    def add(self, gray: np.ndarray, *, first_of_episode: bool, episode_frames: int) -> tuple[int, int, int]:
        """Append (b, H, W) uint8 frames; returns (chunk, file, first frame in the file) of the episode."""
        if first_of_episode and (self.container is None or self.frames + episode_frames > FRAMES_PER_FILE):
            self._open_next()
        start = self.frames
        for g in gray:
            frame = self.av.VideoFrame.from_ndarray(np.ascontiguousarray(g), format="gray")
            frame.pts = self.frames
            for packet in self.stream.encode(frame.reformat(format="yuv420p")):
                self.container.mux(packet)
            self.frames += 1
        if first_of_episode:
            self._episode_start = start
        return self.file // CHUNKS_SIZE, self.file, self._episode_start

    def _open_next(self) -> None:
        self.close()
        self.file += 1
        self.frames = 0
        path = self.root / VIDEO_PATH.format(
            video_key=self.key, chunk_index=self.file // CHUNKS_SIZE, file_index=self.file
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = self.av.open(str(path), mode="w")
        self.stream = self.container.add_stream(self.encoder, rate=self.fps, options=dict(self.options))
        self.stream.width, self.stream.height, self.stream.pix_fmt = self.width, self.height, "yuv420p"
        self.stream.time_base = Fraction(1, self.fps)

    def close(self) -> None:
        if self.container is not None:
            for packet in self.stream.encode():
                self.container.mux(packet)
            self.container.close()
            self.container = None
