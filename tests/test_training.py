"""Training reads the train split only: its statistics and its samples come from train episodes, the
per-epoch validation from val episodes, and no test episode is ever opened. Checked by recording every
episode object the run opens, against the split of each episode read here from the store's table."""

import shutil

import pandas as pd
import pytest

LANDMARKS = (
    'name = "lm"\n[model]\nkind = "landmarks"\nwidth = 4\n'
    "[train]\nbatch = 4\nepochs = 1\nsamples_per_epoch = 8\nval_samples = 4\nlr = 1e-3\nworkers = 0\n"
)


@pytest.mark.parametrize("config", ["landmarks", "act-tiny"])
def test_training_and_its_statistics_never_read_a_val_or_test_episode(tiny_store, tmp_path, monkeypatch, config):
    """The tiny store's two subjects are one train, one val: re-split by episode (only the splits stage
    runs again) so that all three splits exist."""
    from helpers import REPO, TINY_MANIFEST, TINY_PIPELINE

    from xspine_data.pipeline import build
    from xspine_data.store import Store
    from xspine_model.config import load_config
    from xspine_model.datasets.windows import ChunkDataset
    from xspine_model.policies import kind_module
    from xspine_model.training.train import train

    if config == "landmarks":
        (tmp_path / "lm.toml").write_text(LANDMARKS)
        cfg = load_config(tmp_path / "lm.toml")
    else:
        cfg = load_config(REPO / "pipelines" / "act-tiny.toml")
    store = tmp_path / "store"
    shutil.copytree(tiny_store, store)
    pipeline = tmp_path / "split.toml"
    split = '[splits]\ntrain = 0.5\nval = 0.25\ntest = 0.25\nby = "episode"\n'
    pipeline.write_text(TINY_PIPELINE.read_text() + split)
    res = build(str(TINY_MANIFEST), str(pipeline), str(store), workers=1)
    assert res.ok and not res.record["stages"]["episodes"]["built"]  # nothing rebuilt but the split
    episodes = pd.read_parquet(store / "manifests" / "episodes.parquet")
    split_of_key = dict(zip(episodes["key"], episodes["split"]))
    assert set(split_of_key.values()) == {"train", "val", "test"}

    phase = ["setup"]
    opened = []  # (phase, split of the subject whose episode was opened)
    real_open = Store.open_object

    def spy(self, stage, key):
        if stage == "episodes":
            opened.append((phase[0], split_of_key[key]))
        return real_open(self, stage, key)

    kind = kind_module(cfg.model.kind)
    real_stats = kind.train_stats

    def stats_spy(*a, **k):
        phase[0] = "stats"
        try:
            return real_stats(*a, **k)
        finally:
            phase[0] = "setup"

    real_item = ChunkDataset.__getitem__

    def item_spy(self, i):
        before, phase[0] = phase[0], f"samples:{self.split}"
        try:
            return real_item(self, i)
        finally:
            phase[0] = before

    monkeypatch.setattr(Store, "open_object", spy)
    monkeypatch.setattr(kind, "train_stats", stats_spy)
    monkeypatch.setattr(ChunkDataset, "__getitem__", item_spy)
    train(str(store), str(tmp_path / "run"), cfg, progress=False)

    by_phase = {}
    for p, split in opened:
        by_phase.setdefault(p, set()).add(split)
    assert by_phase["stats"] == {"train"}  # statistics: train subjects only
    assert by_phase["samples:train"] == {"train"}  # every training sample
    assert by_phase["samples:val"] == {"val"}  # the per-epoch validation loss: val subjects
    assert "test" not in {split for _, split in opened}  # a test subject's episode is never opened
