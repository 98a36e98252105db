"""DAgger's corrections: the corrective expert, the corrections stage, training on the union, dagger."""

import dataclasses
import math
import shutil

import numpy as np
import pandas as pd
import pytest
from helpers import REPO
from typer.testing import CliRunner

from xspine_data.config import EpisodeParams
from xspine_data.dataset import Episodes
from xspine_data.episode_scene import Target, corrective_actions, path_mm
from xspine_data.errors import ConfigError
from xspine_data.motion import INSERTION, NAVIGATION, apply_action, frame, replay
from xspine_data.store import Store
from xspine_model.cli import app

LM_CONFIG = (
    'name = "lm"\n[model]\nkind = "landmarks"\nwidth = 4\n'
    "[train]\nbatch = 4\nepochs = 1\nsamples_per_epoch = 8\nval_samples = 4\nlr = 1e-3\nworkers = 0\n"
)


def _target() -> Target:
    entry, target = np.array([10.0, -5.0, 3.0]), np.array([14.0, 30.0, 1.0])
    return Target("s/L1/left", "left", entry, target, np.array([1.0, 0.0, 0.0]), np.zeros(3), np.array([0, 1.0, 0]))


def _rotated(axis: np.ndarray, deg: float, about: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    about = about / np.linalg.norm(about)
    return Rotation.from_rotvec(math.radians(deg) * about).apply(axis)


def test_the_corrective_expert_reaches_the_plan_from_any_pose_at_the_given_pace():
    tgt, ep = _target(), EpisodeParams(steps=40, min_phase_steps=6)
    rng = np.random.default_rng(4)
    for _ in range(20):
        tip = tgt.entry + rng.normal(0, 20, 3)
        pose = frame(tip, _rotated(tgt.axis, rng.uniform(1, 30), rng.normal(size=3)), tgt.right)
        pace = rng.uniform(0.5, 3.0)
        a = corrective_actions(pose, tgt, ep, pace)
        end = replay(pose, a)[-1]
        assert np.allclose(end[:3, 3], tgt.target, atol=1e-6)  # the tip at the target
        assert np.allclose(end[:3, 2], tgt.axis, atol=1e-6)  # on the planned axis
        assert a[0, 7 + NAVIGATION] == 1.0 and np.all(a[:, 10] == 0)  # left
        first = np.linalg.norm(a[0, 0:3])  # under way: the first move at constant speed, at most the pace
        assert 0.5 * pace <= first <= pace + 1e-9 or np.linalg.norm(tip - tgt.entry) < pace
        assert len(a) <= math.ceil(path_mm(pose, tgt, ep) / pace) + 3 * ep.min_phase_steps + 1


def test_a_pose_on_the_plan_past_the_entry_goes_on_inserting():
    tgt, ep = _target(), EpisodeParams(steps=40, min_phase_steps=6)
    length = np.linalg.norm(tgt.target - tgt.entry)
    pose = frame(tgt.entry + 12.0 * tgt.axis, tgt.axis, tgt.right)
    a = corrective_actions(pose, tgt, ep, pace_mm=2.0)
    assert np.all(a[:, 7 + INSERTION] == 1.0) and np.allclose(a[:, 0:6], 0.0, atol=1e-9)
    assert a[:, 6].sum() == pytest.approx(length - 12.0) and len(a) == math.ceil((length - 12.0) / 2.0) + 1
    tilted = frame(tgt.entry + 12.0 * tgt.axis + [0.3, 0, 0], _rotated(tgt.axis, 0.4, np.array([0, 0, 1.0])), tgt.right)
    c = corrective_actions(tilted, tgt, ep, pace_mm=2.0)
    assert np.all(c[:, 7 + INSERTION] == 1.0)  # near enough: it goes on inserting, and ends on the plan
    assert np.allclose(replay(tilted, c)[-1], tgt.final_pose, atol=1e-9)
    off = frame(tgt.entry + 12.0 * tgt.axis + [2.0, 0, 0], tgt.axis, tgt.right)  # inside the bone, off the plan
    b = corrective_actions(off, tgt, ep, pace_mm=2.0)
    assert b[0, 7 + NAVIGATION] == 1.0  # back out to the entry first
    assert np.allclose(replay(off, b)[-1][:3, 3], tgt.target, atol=1e-6)


@pytest.fixture(scope="module")
def checkpoints(tiny_store, tmp_path_factory):
    """A tiny landmark run and a tiny ACT run on the tiny store (weights barely trained)."""
    from xspine_model.config import RunConfig, load_config
    from xspine_model.training.train import train

    root = tmp_path_factory.mktemp("corr")
    (root / "lm.toml").write_text(LM_CONFIG)
    train(str(tiny_store), str(root / "lm"), load_config(root / "lm.toml"), progress=False)
    act = load_config(REPO / "pipelines" / "act-tiny.toml")
    model = dataclasses.replace(act.model, ensemble_m=-0.5)  # its rollouts' own ensembling weight
    act = RunConfig(act.name, model, type(act.train)(**{**act.train.__dict__, "epochs": 1, "samples_per_epoch": 8}))
    train(str(tiny_store), str(root / "act"), act, progress=False)
    return root


@pytest.fixture
def store_copy(tiny_store, tmp_path):
    dest = tmp_path / "store"
    shutil.copytree(tiny_store, dest)
    return dest


def _train_subjects(store: Store, split: str = "train") -> set[str]:
    return {r["subject"] for r in store.read_table("splits").to_pylist() if r["split"] == split}


def test_corrections_are_train_only_reproducible_byte_for_byte_and_keyed_by_the_checkpoint(
    checkpoints, store_copy, tmp_path
):
    from xspine_model.dagger import corrections

    twin = tmp_path / "twin"
    shutil.copytree(store_copy, twin)
    lm = checkpoints / "lm" / "checkpoints" / "best.safetensors"
    res = corrections.build(str(store_copy), lm, workers=1, repeats=2)
    assert res.ok and res.record["stages"]["corrections"]["built"]
    st = Store(store_copy)
    rows = st.read_table("corrections").to_pylist()
    trajectories = [r for r in st.read_table("trajectories").to_pylist() if r["accepted"] and r["split"] == "train"]
    assert len(rows) == 2 * len(trajectories) > 0
    assert {r["subject"] for r in rows} == _train_subjects(st) and {r["split"] for r in rows} == {"train"}
    assert {r["source"] for r in rows} == {"correction"} and {r["policy_digest"] for r in rows} == {
        corrections.file_digest(lm)
    }
    # they join the train split, never val or test
    d = rows[0]["policy_digest"]
    assert len(Episodes(st, split="train", corrections=[d])) == len(Episodes(st, split="train")) + len(rows)
    for split in ("val", "test"):
        assert not any(r["stage"] == "corrections" for r in Episodes(st, split=split, corrections=[d]).rows.values())
    # the same store, checkpoint and params: the same objects, byte for byte
    corrections.build(str(twin), lm, workers=2, repeats=2)
    a, b = (
        sorted((store_copy / "objects" / "corrections").rglob("*")),
        sorted((twin / "objects" / "corrections").rglob("*")),
    )
    assert [p.relative_to(store_copy) for p in a] == [p.relative_to(twin) for p in b]
    assert all(x.read_bytes() == y.read_bytes() for x, y in zip(a, b) if x.is_file())
    # the same checkpoint again: all reused; another checkpoint: new keys, merged into the table
    again = corrections.build(str(store_copy), lm, workers=1, repeats=2)
    assert len(again.record["stages"]["corrections"]["reused"]) == len(rows)
    other = checkpoints / "lm" / "checkpoints" / "last.safetensors"
    if corrections.file_digest(other) == d:  # one epoch: best and last are the same weights
        other = tmp_path / "other.safetensors"
        _perturbed_copy(lm, other)
    more = corrections.build(str(store_copy), other, workers=1, repeats=1, round=2)
    assert len(more.record["stages"]["corrections"]["built"]) == len(trajectories)
    table = st.read_table("corrections").to_pylist()
    assert len(table) == 3 * len(trajectories) and {r["round"] for r in table} == {1, 2}
    assert not {u.key for u in more.plan.units} & {r["key"] for r in rows}
    from xspine_data.pipeline import verify

    assert verify(st) == []


def _perturbed_copy(src, dest):
    from safetensors.torch import load_file, safe_open, save_file

    with safe_open(str(src), framework="pt") as f:
        meta = f.metadata()
    tensors = load_file(str(src))
    name = next(k for k, v in tensors.items() if v.is_floating_point())
    tensors[name] = tensors[name] + 1e-3
    save_file(tensors, str(dest), metadata=meta)


def test_corrections_roll_out_with_the_policys_own_m_unless_told_another(checkpoints, tiny_store, tmp_path):
    from xspine_model.config import RunConfig, load_config
    from xspine_model.dagger.corrections import make_params
    from xspine_model.training.checkpoint import CheckpointError, load
    from xspine_model.training.train import train

    store = Store(str(tiny_store))
    assert make_params(store, checkpoints / "act").m == -0.5  # the fixture's [model] ensemble_m
    assert make_params(store, checkpoints / "act", m=0.2).m == 0.2
    assert make_params(store, checkpoints / "lm").m == 0.01  # a policy that names none: ACT's
    # a warm start (a DAgger round) may change the rollout's m, not the network
    best = checkpoints / "act" / "checkpoints" / "best.safetensors"
    start = load(best)[0].cfg
    tiny = load_config(REPO / "pipelines" / "act-tiny.toml")
    warm = dataclasses.replace(tiny.train, epochs=1, samples_per_epoch=8, val_samples=4, init_from=str(best))
    other_m, other_net = dataclasses.replace(start, ensemble_m=0.2), dataclasses.replace(start, dropout=0.2)
    train(str(tiny_store), str(tmp_path / "warm"), RunConfig("w", other_m, warm), progress=False)
    assert make_params(store, tmp_path / "warm").m == 0.2
    with pytest.raises(CheckpointError, match="another model"):
        train(str(tiny_store), str(tmp_path / "other"), RunConfig("o", other_net, warm), progress=False)
    # a DAgger start, copied as round 0, takes the run config's rollout settings and keeps its network
    import torch
    from safetensors.torch import load_file

    from xspine_model.dagger.rounds import _adopt

    _adopt(checkpoints / "act", tmp_path / "round-0", other_net)
    adopted = tmp_path / "round-0" / "checkpoints" / "best.safetensors"
    assert load(adopted)[0].cfg == start and load(best)[0].cfg == start  # other_net differs in the network only
    _adopt(checkpoints / "act", tmp_path / "round-0b", other_m)
    adopted = tmp_path / "round-0b" / "checkpoints" / "best.safetensors"
    assert load(adopted)[0].cfg == other_m and make_params(store, tmp_path / "round-0b").m == 0.2
    theirs, ours = load_file(str(best)), load_file(str(adopted))
    assert theirs.keys() == ours.keys() and all(torch.equal(theirs[k], ours[k]) for k in theirs)


def test_with_beta_one_the_expert_drives_and_its_labels_reach_the_plan(checkpoints, store_copy):
    from xspine_model.dagger import corrections

    act = checkpoints / "act" / "checkpoints" / "best.safetensors"
    res = corrections.build(str(store_copy), act, workers=1, beta=1.0)
    assert res.ok
    st = Store(store_copy)
    eps = Episodes(st, split="train", corrections=[corrections.file_digest(act)])
    for row in (r for r in eps.rows.values() if r["stage"] == "corrections"):
        ep = eps.open(row["episode"])
        g = st.open_object("corrections", row["key"])
        executed = np.asarray(g["executed"][...])
        # no stop at the planned depth: the expert's stops, executed at the target, stood still for
        # ACT's stop_steps, and ACT said it was done
        assert row["stopped"] == "policy"
        drove = np.asarray(g["expert_executed"][...])
        assert drove[:-1].all() and not drove[-1] and not executed[-1].any()  # the last row: the policy's stop
        assert np.array_equal(executed[:-1], np.asarray(g["chunks"][...])[:-1, 0])  # the expert's first action
        end = apply_action(ep.poses[-1], executed[-1])
        target = np.asarray(ep.attrs["target_mm"])
        axis = target - np.asarray(ep.attrs["entry_mm"])
        assert np.linalg.norm(end[:3, 3] - target) < 1e-3  # the expert's labels took it to the plan
        assert end[:3, 2] @ axis / np.linalg.norm(axis) > math.cos(math.radians(0.01))
        acts, mask = ep.window(5, 7)
        assert np.array_equal(acts[mask], np.asarray(g["chunks"][...])[5, : mask.sum()])


def test_corrections_under_a_shot_budget_end_at_the_shot_past_it_and_keep_unlimited_keys(checkpoints, store_copy):
    from xspine_model.dagger import corrections

    act = checkpoints / "act" / "checkpoints" / "best.safetensors"
    st = Store(store_copy)
    unlimited = corrections.make_params(st, act, beta=1.0)
    assert "shots" not in unlimited.to_dict()  # the keys of corrections built before budgets stand
    assert corrections.make_params(st, act, beta=1.0, shots=3).to_dict()["shots"] == 3
    with pytest.raises(ConfigError, match="shots"):
        corrections.make_params(st, act, shots=-1)
    res = corrections.build(str(store_copy), act, workers=1, beta=1.0, shots=3)
    assert res.ok
    rows = [r for r in st.read_table("corrections").to_pylist() if r["policy_digest"] == unlimited.policy_digest]
    assert rows and all(r["stopped"] == "out_of_shots" for r in rows)
    for row in rows:  # ACT asks at every step: shots at steps 0, 1, 2, and the fourth one asked for ends it
        g = st.open_object("corrections", row["key"])
        executed, drove = np.asarray(g["executed"][...]), np.asarray(g["expert_executed"][...])
        assert len(executed) == 4 and row["steps"] == 4
        assert drove[:3].all() and not drove[3] and not executed[3].any()


def test_a_bad_checkpoint_fails_with_one_line_and_builds_nothing(store_copy, tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    r = CliRunner().invoke(app, ["corrections", str(bad), "--store", str(store_copy)])
    assert r.exit_code == 1 and "not a readable safetensors checkpoint" in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert Store(store_copy).read_table("corrections") is None
    r = CliRunner().invoke(app, ["corrections", str(tmp_path / "missing"), "--store", str(store_copy)])
    assert r.exit_code == 1 and "does not exist" in r.output


def test_training_on_the_union_reads_the_expert_chunks_of_the_corrections(checkpoints, store_copy, tmp_path):
    from xspine_model.config import load_config
    from xspine_model.dagger import corrections
    from xspine_model.datasets.windows import dataset_digest
    from xspine_model.training.train import train

    lm = checkpoints / "lm"
    corrections.build(str(store_copy), lm, workers=1)
    digest = corrections.file_digest(lm / "checkpoints" / "best.safetensors")
    cfg_path = tmp_path / "union.toml"
    cfg_path.write_text(
        LM_CONFIG.replace(
            "workers = 0\n",
            f'workers = 0\ncorrections = ["{digest}"]\ninit_from = "{lm}/checkpoints/best.safetensors"\n',
        )
    )
    cfg = load_config(cfg_path)
    summary = train(str(store_copy), str(tmp_path / "union"), cfg, progress=False)
    st = Store(store_copy)
    assert summary["dataset_digest"] == dataset_digest(st, "train", (digest,)) != dataset_digest(st, "train")
    from xspine_model.datasets.windows import ChunkDataset, Stats
    from xspine_model.policies.landmarks import Stats as LandmarkStats
    from xspine_model.policies.landmarks import dataset

    lm_stats = LandmarkStats(0.0, 1.0, 1.0, 0.1, 1.0, (1, 1, 1))
    ds = dataset(str(store_copy), "train", cfg, lm_stats, 4, 0, None, training=True)
    assert any("/correction/" in i for i in ds.ids) and len(ds.ids) > len(Episodes(st, split="train"))
    # the samples of a correction episode: read here straight from its object with zarr
    import zarr

    rows = pd.read_parquet(store_copy / "manifests" / "corrections.parquet")
    row = rows[rows["policy_digest"] == digest].iloc[0]
    eid = row["episode"]
    assert eid in ds.ids and "/correction/" in eid
    g = zarr.open_group(str(store_copy / "objects" / "corrections" / row["key"][:2] / f"{row['key']}.zarr"), mode="r")
    chunks, steps = np.asarray(g["chunks"][...]), np.asarray(g["chunk_steps"][...])
    poses, P = np.asarray(g["poses"][...]), np.asarray(g["projections"][...])
    unit = Stats((0.0,) * 11, (1.0,) * 11, 0.0, 1.0)  # no normalisation: the labels as stored
    windows = ChunkDataset(str(store_copy), "train", ("ap", "lat"), 5, unit, 4, 0, None, corrections=(digest,))
    for t in (0, len(poses) // 2, len(poses) - 1):
        item = windows.item(eid, t)  # the ACT windows: the expert's chunk from the visited pose, not the actions
        n = min(5, int(steps[t]))
        np.testing.assert_allclose(item["actions"][:n].numpy(), chunks[t, :n], atol=1e-6)
        held = np.repeat(chunks[t, n - 1 : n], 5 - n, axis=0)  # past the label's end: its final stop, held
        np.testing.assert_allclose(item["actions"][n:].numpy(), held, atol=1e-6)
        assert item["mask"].numpy().all()
        labels = ds.item(eid, t)  # the landmark labels: the visited pose's tip, through the stored cameras
        h = P @ np.append(poses[t][:3, 3], 1.0)
        np.testing.assert_allclose(labels["uv"][:, 0].numpy(), h[:, :2] / h[:, 2:3], atol=1e-3)


def test_dagger_runs_rounds_resumes_and_refuses_other_settings(checkpoints, store_copy, tmp_path):
    import pandas as pd

    cfg = tmp_path / "lm.toml"
    cfg.write_text(LM_CONFIG)
    out = tmp_path / "dagger"
    args = ["dagger", "--store", str(store_copy), "--config", str(cfg), "--out", str(out), "--rounds", "1"]
    args += ["--round-epochs", "1", "--start", str(checkpoints / "lm"), "-j", "1"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    rounds = pd.read_parquet(out / "rounds.parquet")
    assert list(rounds["round"]) == [0, 1] and rounds["corrections"].tolist()[1] > 0
    assert rounds["val_rollouts"].min() > 0 and rounds["policy_digest"].nunique() == 2
    log = (out / "round-1" / "log.csv").read_text()
    (out / "rounds.parquet").unlink()  # as if killed before the table was written
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert (out / "round-1" / "log.csv").read_text() == log  # the finished training was reused
    same = ["round", "policy_digest", "corrections", "correction_steps", "val_rollouts", "val_acceptable_pct"]
    assert pd.read_parquet(out / "rounds.parquet")[same].equals(rounds[same])
    val = pd.read_parquet(out / "round-1" / "val.parquet")  # the round's val table, counted here by hand
    assert rounds["val_complete_pct"].iloc[1] == pytest.approx(100.0 * val["complete"].mean())
    r = CliRunner().invoke(app, [*args[:-4], "--round-epochs", "2", *args[-2:]])
    assert r.exit_code == 1 and "other settings (settings.round_epochs" in r.output
    import json

    record = json.loads((out / "dagger.json").read_text())
    del record["config"]["train"]["subjects"]  # a run recorded before that option existed resumes
    (out / "dagger.json").write_text(json.dumps(record))
    assert CliRunner().invoke(app, args).exit_code == 0
    longer = [*args[: args.index("--rounds") + 1], "2", *args[args.index("--rounds") + 2 :]]
    r = CliRunner().invoke(app, longer)  # more rounds extend the run
    assert r.exit_code == 0, r.output
    assert (out / "round-1" / "log.csv").read_text() == log
    extended = pd.read_parquet(out / "rounds.parquet")
    assert list(extended["round"]) == [0, 1, 2] and extended[same].iloc[:2].equals(rounds[same])
    assert json.loads((out / "dagger.json").read_text())["settings"]["rounds"] == 2


def test_the_corrections_stage_is_a_plugin_the_runner_finds_but_build_never_runs(tiny_store):
    from xspine_data import stages
    from xspine_data.errors import NotFoundError
    from xspine_data.pipeline import build_stage
    from xspine_model.dagger import corrections

    assert stages.plugins()["corrections"] == "xspine_model.dagger.corrections" and "corrections" not in stages.NAMES
    assert stages.get("corrections") is corrections
    with pytest.raises(NotFoundError, match="Did you mean 'corrections'"):
        stages.get("correction")
    with pytest.raises(ConfigError, match="pipeline stage"):
        build_stage(str(tiny_store), "episodes", None)
    with pytest.raises(ConfigError, match="from xspine-model corrections"):
        corrections.params(None)
    assert stages.stage_of_table("corrections") == "corrections"


def test_a_round_after_the_first_keeps_the_epoch_it_is_told():
    from xspine_model.config import load_config
    from xspine_model.dagger.rounds import DaggerSettings, round_config

    cfg = load_config(REPO / "pipelines" / "act.toml")
    digest = "ab" * 32
    for keep in ("val", "last"):
        s = DaggerSettings(round_epochs=4, round_lr=1e-4, round_keep=keep)
        first, later = round_config(cfg, s, 0, [], None), round_config(cfg, s, 1, [digest], REPO / "best.safetensors")
        assert first.train == cfg.train  # round 0 is the config's run
        assert (later.train.keep, later.train.epochs, later.train.lr, later.train.corrections) == (
            keep,
            4,
            1e-4,
            (digest,),
        )
        cold = round_config(cfg, dataclasses.replace(s, warm=False), 1, [digest], None)
        assert cold.train.keep == keep and cold.train.epochs == cfg.train.epochs and cold.train.init_from == ""
    with pytest.raises(ConfigError, match="round_keep"):
        DaggerSettings(round_keep="best")
