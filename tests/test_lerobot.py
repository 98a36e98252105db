"""LeRobotDataset v3.0 export, read back with `datasets` and PyAV (the `lerobot` package itself would
replace the CPU torch with a CUDA build: see docs/export.md) and checked against the store."""

import json
import shutil

import av
import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from xspine_data.dataset import Episodes
from xspine_data.errors import ConfigError
from xspine_data.export import lerobot


@pytest.fixture(scope="module")
def export(tiny_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("lr") / "tiny-lerobot"
    summary = lerobot.export(tiny_store, out)
    return out, summary


# LeRobot's published v3.0 layout, written out here from its documentation (LeRobotDataset v3.0: info.json's
# keys and path templates, the episodes metadata file, one video key per camera), not read from the exporter
V3_INFO_KEYS = {
    "codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks", "chunks_size",
    "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits", "data_path", "video_path", "features",
}  # fmt: skip
V3_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V3_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
V3_EPISODES = "meta/episodes/chunk-000/file-000.parquet"
VIDEO_KEYS = {
    "ap": "observation.images.ap", "lat": "observation.images.lat",
    "ap-crop": "observation.images.ap_crop", "lat-crop": "observation.images.lat_crop",
}  # fmt: skip


def _gray(p: np.ndarray, p_max: float) -> np.ndarray:
    """The documented tone map, by hand: round(255 min(p / p_max, 1)), p >= 0."""
    return np.floor(255.0 * np.minimum(p / p_max, 1.0) + 0.5).astype(int)


def _decode(path) -> np.ndarray:
    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def test_layout_and_info(export, tiny_store):
    out, summary = export
    info = json.loads((out / "meta" / "info.json").read_text())
    assert V3_INFO_KEYS <= set(info) and info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert (info["data_path"], info["video_path"]) == (V3_DATA_PATH, V3_VIDEO_PATH)
    assert (out / V3_EPISODES).exists() and (out / "data" / "chunk-000" / "file-000.parquet").exists()
    for name, f in info["features"].items():
        assert {"dtype", "shape", "names"} <= set(f), name
    eps = Episodes(tiny_store)
    n = sum(eps.open(i).steps for i in eps.ids)
    assert info["total_episodes"] == len(eps.ids) == summary["episodes"] and info["total_frames"] == n
    assert info["features"]["action"]["shape"] == [11] and info["features"]["observation.state"]["shape"] == [7]
    views = eps.open(eps.ids[0]).views
    assert {k for k, f in info["features"].items() if f["dtype"] == "video"} == {VIDEO_KEYS[v] for v in views}
    for v in views:
        f = info["features"][VIDEO_KEYS[v]]
        assert f["dtype"] == "video" and f["info"]["video.codec"] == "h264" and f["shape"][2] == 3
        assert (out / "videos" / VIDEO_KEYS[v] / "chunk-000" / "file-000.mp4").exists()
    assert (out / info["data_path"].format(chunk_index=0, file_index=0)).exists()
    assert (out / "meta" / "stats.json").exists() and (out / "meta" / "tasks.parquet").exists()


def test_episodes_splits_and_tasks_match_the_store(export, tiny_store):
    out, _ = export
    info = json.loads((out / "meta" / "info.json").read_text())
    meta = pd.read_parquet(out / V3_EPISODES)
    table = pd.read_parquet(tiny_store / "manifests" / "episodes.parquet").set_index("episode")
    for split, span in info["splits"].items():
        lo, hi = map(int, span.split(":"))
        assert set(meta.iloc[lo:hi]["split"]) == {split}
    assert meta["episode_index"].tolist() == list(range(len(meta)))
    assert (meta["dataset_from_index"].iloc[1:].values == meta["dataset_to_index"].iloc[:-1].values).all()
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    for _, r in meta.iterrows():
        row = table.loc[r["xspine_episode"]]
        assert (r["subject"], r["level"], r["side"], r["split"]) == (
            row["subject"],
            str(row["level"]),
            row["side"],
            row["split"],
        )
        assert list(r["tasks"]) == [f"insert the cannula through the {row['side']} pedicle of {row['level']}"]
        assert r["length"] == r["dataset_to_index"] - r["dataset_from_index"]
        assert r["tasks"][0] in tasks.index


def test_frames_read_with_datasets_equal_the_store(export, tiny_store, tmp_path, monkeypatch):
    import datasets

    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    out, _ = export
    ds = datasets.load_dataset("parquet", data_files=str(out / "data" / "*" / "*.parquet"), split="train")
    df = ds.to_pandas()
    meta = pd.read_parquet(out / V3_EPISODES)
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    assert df["index"].tolist() == list(range(len(df)))
    eps = Episodes(tiny_store)
    for _, r in meta.iterrows():
        ep = eps.open(r["xspine_episode"])
        rows = df.iloc[r["dataset_from_index"] : r["dataset_to_index"]]
        assert (rows["episode_index"] == r["episode_index"]).all()
        assert rows["frame_index"].tolist() == list(range(ep.steps))
        np.testing.assert_allclose(rows["timestamp"], np.arange(ep.steps) / 10, atol=1e-6)
        np.testing.assert_array_equal(np.stack(rows["action"]), ep.actions.astype(np.float32))
        state = np.stack(rows["observation.state"]).astype(np.float64)
        np.testing.assert_allclose(state[:, :3], ep.poses[:, :3, 3], atol=1e-4)
        rot = Rotation.from_quat(state[:, 3:]).as_matrix()  # a second formulation of the stored rotation
        np.testing.assert_allclose(rot, ep.poses[:, :3, :3], atol=1e-6)
        assert (state[:, 6] >= 0).all()
        assert set(rows["task_index"]) == {int(tasks.loc[r["tasks"][0], "task_index"])}
    stats = json.loads((out / "meta" / "stats.json").read_text())
    np.testing.assert_allclose(stats["action"]["mean"], np.stack(df["action"]).mean(axis=0), rtol=1e-5, atol=1e-7)
    assert stats["action"]["count"] == [len(df)]


def test_video_frames_are_the_tone_mapped_store_images(export, tiny_store):
    """Decoded with PyAV: every frame within one gray level of the tone-mapped original, and the line
    integrals back within 1.5 gray steps where they did not clip (the figures docs/export.md states)."""
    out, summary = export
    info = json.loads((out / "meta" / "info.json").read_text())
    p_max = info["xspine"]["tone_mapping"]["p_max"]
    meta = pd.read_parquet(out / V3_EPISODES)
    eps = Episodes(tiny_store)
    views = eps.open(eps.ids[0]).views
    clipped = 0
    for vi, v in enumerate(views):
        key = VIDEO_KEYS[v]
        frames = _decode(out / "videos" / key / "chunk-000" / "file-000.mp4")
        assert frames.shape[0] == info["total_frames"]
        assert (frames[..., 0] == frames[..., 1]).all() and (frames[..., 1] == frames[..., 2]).all()  # gray
        for _, r in meta.iterrows():
            ep = eps.open(r["xspine_episode"])
            lo = round(r[f"videos/{key}/from_timestamp"] * info["fps"])
            got = frames[lo : lo + ep.steps, ..., 0].astype(int)
            p = ep.images()[:, vi]
            assert np.abs(got - _gray(p, p_max)).max() <= 1
            ok = p < p_max
            clipped += int((~ok).sum())
            assert np.abs(got / 255.0 * p_max - p)[ok].max() <= 1.5 * p_max / 255.0
    total = info["total_frames"] * len(views) * frames.shape[1] * frames.shape[2]
    assert clipped / total == pytest.approx(summary["clipped_share"], abs=1e-3) and summary["clipped_share"] < 0.002


def test_tone_map_by_hand():
    p = np.array([0.0, 1.0, 2.0, 4.0, 9.0])
    np.testing.assert_array_equal(lerobot.tone_map(p, 4.0), [0, 64, 128, 255, 255])  # 63.75, 127.5 round up
    assert lerobot.tone_map(p, 4.0).dtype == np.uint8


def test_state_quaternion_by_hand():
    """A pose turned 90 deg about z: quaternion (0, 0, sin 45, cos 45)."""
    pose = np.eye(4)
    pose[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    pose[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(lerobot.state_of(pose[None])[0], [1, 2, 3, 0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_a_non_empty_folder_is_refused_and_a_failure_leaves_it_as_it_was(tiny_store, tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    with pytest.raises(ConfigError, match="--overwrite"):
        lerobot.export(tiny_store, out)

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(lerobot, "_write_data", broken)
    with pytest.raises(OSError, match="disk full"):
        lerobot.export(tiny_store, out, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["out"] and (out / "mine.txt").read_text() == "keep"
    monkeypatch.undo()
    lerobot.export(tiny_store, out, ["val"], overwrite=True)
    assert not (out / "mine.txt").exists()
    info = json.loads((out / "meta" / "info.json").read_text())
    assert list(info["splits"]) == ["val"]
    shutil.rmtree(out)


def test_bad_options_are_one_line(tiny_store, tmp_path):
    with pytest.raises(ConfigError, match="splits among"):
        lerobot.export(tiny_store, tmp_path / "a", ["training"])
    with pytest.raises(ConfigError, match="codec"):
        lerobot.export(tiny_store, tmp_path / "b", codec="mjpeg")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_the_cli_exports_and_refuses_a_non_empty_folder(tiny_store, tmp_path):
    from typer.testing import CliRunner

    from xspine_data.cli import app

    out = tmp_path / "lr"
    runner = CliRunner()
    r = runner.invoke(
        app, ["export", "--store", str(tiny_store), "--format", "lerobot", "--out", str(out), "--split", "val"]
    )
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.strip().splitlines()[-1])["episodes"] == len(Episodes(tiny_store, split="val"))
    r = runner.invoke(app, ["export", "--store", str(tiny_store), "--out", str(out)])
    assert r.exit_code == 1 and "--overwrite" in r.output
    r = runner.invoke(app, ["export", "--store", str(tiny_store), "--format", "rlds", "--out", str(tmp_path / "x")])
    assert r.exit_code == 1 and "lerobot" in r.output


def test_the_tone_map_rounds_halves_up_as_documented():
    """Stored line integrals are multiples of 1/4096, so 255 p / p_max can be an exact half: with the
    p_max the tiny store gave, 6098 / 4096 and 18294 / 4096 map to 42.5 and 127.5 exactly."""
    p_max = 8.9326171875
    p = np.array([0.0, 6098 / 4096, 18294 / 4096, 2 * p_max])
    assert (255.0 * np.minimum(p[1:3] / p_max, 1.0)).tolist() == [42.5, 127.5]
    assert lerobot.tone_map(p, p_max).tolist() == [0, 43, 128, 255]
