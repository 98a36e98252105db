"""ACT: shapes, loss, checkpoints (never unpickled), training on the tiny store.

Regression artifact: tests/data/act_tiny_outputs.json pins a seeded tiny
model's outputs on a seeded input. If a deliberate model change moves them,
regenerate with ``python tests/test_act.py --regenerate`` and say why in the
commit.
"""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from xspine_data.errors import ConfigError
from xspine_model.config import RunConfig, load_config
from xspine_model.datasets.windows import Stats
from xspine_model.policies import parameter_count
from xspine_model.policies.act import ACT, act_loss, sine_2d
from xspine_model.policies.act import Config as ModelConfig
from xspine_model.training import checkpoint

REPO = Path(__file__).resolve().parents[1]
TINY = load_config(REPO / "pipelines" / "act-tiny.toml")
PAPER = load_config(REPO / "pipelines" / "act-paper.toml")
PINNED = Path(__file__).parent / "data" / "act_tiny_outputs.json"
STATS = Stats(tuple([0.0] * 11), tuple([1.0] * 11), 2.0, 1.0)


def _tiny_model(seed=0):
    torch.manual_seed(seed)
    return ACT(TINY.model).eval()


def _input(seed=1, px=64, views=4):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(2, views, px, px, generator=g), torch.tensor([0, 1])


def test_shapes_through_the_model_and_parameter_counts(capsys):
    m = ACT(TINY.model)
    x, side = _input()
    feats = m.backbone(x.reshape(8, 1, 64, 64))
    assert feats.shape == (8, 8 * TINY.model.backbone_width, 2, 2)  # stride 32
    acts = torch.randn(2, TINY.model.chunk, 11)
    mask = torch.ones(2, TINY.model.chunk, dtype=torch.bool)
    mask[1, 4:] = False
    pred, mu, logvar = m(x, side, acts, mask)
    assert pred.shape == (2, TINY.model.chunk, 11) and mu.shape == logvar.shape == (2, TINY.model.latent)
    m.eval()
    pred0, none_mu, _ = m(x, side)  # inference: z = 0, no CVAE
    assert pred0.shape == pred.shape and none_mu is None
    with pytest.raises(ValueError, match="Expected 4 views"):
        m(x[:, :2], side)
    counts = {"act-tiny": parameter_count(ACT(TINY.model)), "act-paper": parameter_count(ACT(PAPER.model))}
    print(f"parameters: {counts}")
    assert counts["act-tiny"] < 1e6 < 4e7 < counts["act-paper"] < 8e7
    # decoder depth is what the config says, and every layer's output is used
    assert len(ACT(dataclasses.replace(TINY.model, decoder_layers=3)).decoder.layers) == 3


def test_the_masked_l1_ignores_padding_and_kl_is_zero_at_the_prior():
    pred, target = torch.zeros(1, 4, 11), torch.ones(1, 4, 11)
    target[0, 2:] = 100.0  # padded steps: must not count
    mask = torch.tensor([[True, True, False, False]])
    zeros = torch.zeros(1, 3)
    loss, parts = act_loss(pred, target, mask, zeros, zeros, 5.0)
    assert parts["l1"] == pytest.approx(1.0) and parts["kl"] == pytest.approx(0.0)
    _, parts = act_loss(pred, target, mask, torch.ones(1, 3), zeros, 5.0)  # KL of N(1, 1) vs N(0, 1): 0.5 per dim
    assert parts["kl"] == pytest.approx(1.5) and parts["loss"] == pytest.approx(1.0 + 5.0 * 1.5)


def test_sine_position_codes_are_distinct_and_bounded():
    pe = sine_2d(3, 5, 16)
    assert pe.shape == (15, 16) and pe.abs().max() <= 1.0
    assert torch.cdist(pe, pe).add(torch.eye(15) * 10).min() > 0.1


def test_checkpoint_round_trip_and_pinned_outputs(tmp_path):
    m = _tiny_model()
    x, side = _input()
    with torch.no_grad():
        out = m(x, side)[0]
    checkpoint.save(tmp_path / "c.safetensors", m, STATS, "digest")
    back, stats, meta = checkpoint.load(tmp_path / "c.safetensors", views=TINY.model.views, action_dim=11)
    with torch.no_grad():
        assert torch.equal(back(x, side)[0], out)
    assert stats == STATS and meta["dataset_digest"] == "digest"
    pinned = json.loads(PINNED.read_text())
    assert np.allclose(out.numpy().ravel()[:24], pinned["first"], atol=1e-4)
    assert float(out.sum()) == pytest.approx(pinned["sum"], abs=1e-3)


def test_bad_checkpoints_are_refused_and_never_unpickled(tmp_path):
    m = _tiny_model()
    good = tmp_path / "c.safetensors"
    checkpoint.save(good, m, STATS, "d")
    with pytest.raises(checkpoint.CheckpointError, match="trained on views"):
        checkpoint.load(good, views=("ap", "lat"))
    with pytest.raises(checkpoint.CheckpointError, match="11-D actions"):
        checkpoint.load(good, action_dim=7)
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(good.read_bytes()[:-100])
    with pytest.raises(checkpoint.CheckpointError, match="not a readable safetensors"):
        checkpoint.load(cut)
    pickled = tmp_path / "p.safetensors"
    torch.save({"x": torch.zeros(1)}, pickled)  # a pickle: refused, not loaded
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.load(pickled)
    from safetensors.torch import save_file

    foreign = tmp_path / "f.safetensors"
    save_file({"x": torch.zeros(1)}, str(foreign))
    with pytest.raises(checkpoint.CheckpointError, match="not an xspine policy checkpoint"):
        checkpoint.load(foreign)
    with pytest.raises(checkpoint.CheckpointError, match="does not exist"):
        checkpoint.load(tmp_path / "none.safetensors")
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(str(good), framework="pt") as f:
        meta = dict(f.metadata())
    unknown = tmp_path / "u.safetensors"
    save_file(load_file(str(good)), str(unknown), metadata={**meta, "kind": "diffusion"})
    with pytest.raises(checkpoint.CheckpointError, match="policy kind"):
        checkpoint.load(unknown)
    # written before policy kinds existed: format xspine-act-1, no kind, the model config without one
    legacy = tmp_path / "legacy.safetensors"
    model = {k: v for k, v in json.loads(meta["model"]).items() if k != "kind"}
    old = {k: v for k, v in meta.items() if k != "kind"} | {"format": "xspine-act-1", "model": json.dumps(model)}
    save_file(load_file(str(good)), str(legacy), metadata=old)
    back, _, _ = checkpoint.load(legacy)
    assert isinstance(back, ACT) and back.cfg == m.cfg


def test_configs_refuse_unknown_keys_and_bad_values(tmp_path):
    study = '[model]\npreset = "study"\n'
    for text, needle in (
        (study + "width = 3\n", "unknown key"),
        (study + 'views = ["top"]\n', "model views"),
        (study + '[train]\nschedule = "step"\n', "schedule"),
        (study + "hidden = 30\nheads = 4\n", "divisible"),
        (study + "ensemble_m = true\n", "ensemble_m"),
        (study + "ensemble_m = nan\n", "ensemble_m"),
        (study + "ensemble_m = -40.0\n", "ensemble_m"),
        (study + "stop_steps = -1\n", "stop_steps"),
        (study + "stop_steps = 1.5\n", "stop_steps"),
        (study + "stop_mm = nan\n", "stop_mm"),
        (study + "stop_deg = -0.1\n", "stop_deg"),
    ):
        p = tmp_path / "c.toml"
        p.write_text(text)
        with pytest.raises(ConfigError, match=needle):
            load_config(p)
    assert RunConfig().model == ModelConfig(preset="study")  # a config without [model] backbone cannot be the recipe
    assert ModelConfig(preset="study").ensemble_m == 0.01  # ACT's own, in the study's preset


def test_act_stops_itself_on_its_own_executed_stops_only():
    """ACT's stop (``done``) counts the executed actions that stand still in the insertion phase:
    ``stop_steps`` in a row end it; a moving, turning or navigating one resets the count; 0 never stops."""

    def action(phase, dd=0.0, dp=(0.0, 0.0, 0.0), dw=(0.0, 0.0, 0.0)):
        a = np.zeros(11)
        a[0:3], a[3:6], a[6], a[7 + phase] = dp, dw, dd, 1.0
        return a

    nav, insert = 0, 2
    m = ACT(dataclasses.replace(TINY.model, stop_mm=0.1, stop_deg=0.2, stop_steps=2))
    m.reset()
    for a, done in (
        (action(insert, dd=0.5), False),
        (action(insert, dd=0.05), False),  # one standing action: not yet
        (action(insert, dp=(0.0, 0.0, 0.3)), False),  # moves 0.3 mm: the count starts again
        (action(insert, dw=(np.radians(0.3), 0.0, 0.0)), False),  # turns 0.3 deg
        (action(nav), False),  # standing, but not inserting
        (action(insert, dp=(0.06, 0.0, 0.0), dd=0.06), False),  # the tip moves 0.085 mm: standing
        (action(insert, dw=(0.0, np.radians(0.15), 0.0)), True),  # two in a row
    ):
        m.executed(a)
        assert m.done == done
    m.reset()
    assert not m.done
    never = ACT(dataclasses.replace(TINY.model, stop_steps=0))
    never.reset()
    for _ in range(5):
        never.executed(action(insert))
    assert not never.done


def test_acts_check_shots_follow_its_own_chunks_phase_flags():
    """``check_shots``: after a shot ACT executes its chunk's rest open-loop, asks for the next shot
    where the chunk predicts a phase change and where it runs out, and with no shot left asks for
    none (it finishes the chunk, then stands in its last phase); without the switch every query is
    a shot."""
    from xspine_model.policies import Observation

    h = TINY.model.chunk
    plan = np.zeros((h, 11))
    plan[:, 2] = np.arange(h) + 1.0  # tell the steps apart
    plan[:5, 7], plan[5:, 8] = 1.0, 1.0  # navigation for 5 steps, then orientation
    m = ACT(dataclasses.replace(TINY.model, check_shots=True))
    m._chunk = lambda obs: plan.copy()
    m.reset()
    images = np.zeros((4, 8, 8))

    def obs(t, shot, left=None):
        return Observation(t, images if shot else None, np.zeros((4, 3, 4)), m.views, 0, "L1", left)

    assert m.wants_shot  # nothing to act on yet
    np.testing.assert_array_equal(m.chunk(obs(0, True)), plan)
    for t in range(1, 5):
        assert not m.wants_shot
        np.testing.assert_array_equal(m.chunk(obs(t, False))[: h - t], plan[t:])
    assert m.wants_shot  # the chunk's navigation ends here
    m.chunk(obs(5, True))
    for t in range(1, h):
        assert m.wants_shot == (t == 5)
        m.chunk(obs(t, False))
    assert m.wants_shot  # the chunk ran out
    m.chunk(obs(0, True, left=0))
    for _ in range(h + 3):
        assert not m.wants_shot  # none left: the rest, then standing
        last = m.chunk(obs(0, False, left=0))
    assert not last[:, :7].any() and (last[:, 8] == 1.0).all()
    every = ACT(TINY.model)
    every._chunk = lambda obs: plan.copy()
    every.reset()
    every.chunk(obs(0, True))
    assert every.wants_shot


def test_act_with_check_shots_rolls_out_on_fewer_shots_than_steps(tiny_store):
    """End to end on the tiny store, ACT's network replaced by a chunk of small navigation moves: with
    check shots a rollout takes one shot a chunk (its steps run open-loop), the images are the
    views of those shots, and under a budget ACT never asks past it (it finishes its chunk, then
    stands)."""
    from xspine_model.evaluation.evaluate import evaluate

    h = TINY.model.chunk
    plan = np.zeros((h, 11))
    plan[:, 2], plan[:, 7] = 0.1, 1.0  # 0.1 mm along the shaft a step, navigating
    m = ACT(dataclasses.replace(TINY.model, check_shots=True), STATS).eval()
    m.name, m.meta = "act@checks", {}
    m._chunk = lambda obs: plan.copy()
    rows = evaluate(str(tiny_store), None, split="all", policy=m, limit=2, max_steps=3 * h)
    assert all(r["steps"] == 3 * h and r["shots"] == 3 for r in rows), [(r["steps"], r["shots"]) for r in rows]
    assert all(r["images"] == len(m.views) * r["shots"] and r["dap_gycm2"] > 0 for r in rows)
    capped = evaluate(str(tiny_store), None, split="all", policy=m, limit=2, max_steps=3 * h, shots=1)
    assert all(r["shots"] == 1 and not r["out_of_shots"] and r["steps"] == 3 * h for r in capped)
    assert all(3 * c["dap_gycm2"] == pytest.approx(r["dap_gycm2"]) for c, r in zip(capped, rows, strict=True))


def test_training_overfits_one_episode(tiny_store, tmp_path):
    """The tiny config on one episode (constant lr 1e-3, 320 steps of 8): the L1 of
    normalised actions falls from ~0.85 to below 0.3 (measured 0.18-0.20 on the v3 phantoms'
    images, 0.23 / 0.25 train / val on v5's, whose organs add detail the model must fit)."""
    from xspine_model.training.train import train

    cfg = dataclasses.replace(
        TINY,
        train=dataclasses.replace(TINY.train, epochs=10, samples_per_epoch=256, val_samples=64, schedule="constant"),
    )
    s = train(str(tiny_store), str(tmp_path / "run"), cfg, episodes=["tiny-01/L1/left/0"], progress=False)
    assert s["train_l1"] < 0.3 and s["val_l1"] < 0.3
    run = tmp_path / "run"
    for f in (
        "config.json",
        "stats.json",
        "log.csv",
        "loss.png",
        "summary.json",
        "checkpoints/last.safetensors",
        "checkpoints/best.safetensors",
        "checkpoints/state.pt",
    ):
        assert (run / f).exists(), f
    log = (run / "log.csv").read_text().splitlines()
    assert len(log) == 11 and float(log[1].split(",")[3]) > 0.5  # it started far off
    val = pd.read_csv(run / "log.csv")["val_loss"]
    assert json.loads(checkpoint.read(run / "checkpoints" / "best.safetensors")[0]["epoch"]) == int(val.idxmin())


def test_keep_last_makes_the_final_epoch_the_policy(tiny_store, tmp_path, monkeypatch):
    from xspine_model.training import train as train_module

    real = train_module.evaluate
    scripted = iter([3.0, 1.0, 2.0] * 2)  # the val loss per epoch, lowest in epoch 1, for each run

    def evaluate(*args, **kwargs):  # the real val pass, its loss replaced: what is kept must not hang on the data
        return {**real(*args, **kwargs), "loss": next(scripted)}

    monkeypatch.setattr(train_module, "evaluate", evaluate)
    for keep in ("val", "last"):
        cfg = dataclasses.replace(
            TINY,
            train=dataclasses.replace(
                TINY.train, epochs=3, samples_per_epoch=16, val_samples=8, lr=0.05, schedule="constant", keep=keep
            ),
        )
        run = tmp_path / keep
        train_module.train(str(tiny_store), str(run), cfg, episodes=["tiny-01/L1/left/0"], progress=False)
        epoch = json.loads(checkpoint.read(run / "checkpoints" / "best.safetensors")[0]["epoch"])
        assert epoch == (2 if keep == "last" else 1)
        assert int(pd.read_csv(run / "log.csv")["val_loss"].idxmin()) == 1
    with pytest.raises(ConfigError, match="keep"):
        dataclasses.replace(TINY.train, keep="best")


def test_train_cli_and_resume(tiny_store, tmp_path):
    from typer.testing import CliRunner

    from xspine_model.cli import app

    r = CliRunner().invoke(
        app,
        [
            "train",
            "--store",
            str(tiny_store),
            "--out",
            str(tmp_path / "run"),
            "--config",
            str(REPO / "pipelines" / "act-tiny.toml"),
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "trained" in r.output and "2 epochs" in r.output
    first = (tmp_path / "run" / "checkpoints" / "last.safetensors").read_bytes()
    r = CliRunner().invoke(
        app,
        [
            "train",
            "--store",
            str(tiny_store),
            "--out",
            str(tmp_path / "run"),
            "--config",
            str(REPO / "pipelines" / "act-tiny.toml"),
            "--no-progress",
            "--resume",
        ],
    )
    assert (
        r.exit_code == 0 and (tmp_path / "run" / "checkpoints" / "last.safetensors").read_bytes() == first
    )  # nothing left to do
    r = CliRunner().invoke(
        app,
        [
            "train",
            "--store",
            str(tmp_path / "empty"),
            "--out",
            str(tmp_path / "r2"),
            "--config",
            str(REPO / "pipelines" / "act-tiny.toml"),
        ],
    )
    assert r.exit_code == 1 and "no episodes table" in r.output


if __name__ == "__main__" and "--regenerate" in sys.argv:
    m = _tiny_model()
    x, side = _input()
    with torch.no_grad():
        out = m(x, side)[0]
    PINNED.write_text(json.dumps({"first": out.numpy().ravel()[:24].tolist(), "sum": float(out.sum())}, indent=1))
    print(f"wrote {PINNED}")


def test_two_process_ddp_on_gloo(tiny_store, tmp_path):
    """torchrun with 2 CPU processes (gloo): each rank takes half of every epoch's
    samples, so an epoch is half the steps; rank 0 writes the run folder."""
    import os
    import subprocess

    run = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "xspine_model.cli",
        "train",
        "--store",
        str(tiny_store),
        "--out",
        str(run),
        "--config",
        str(REPO / "pipelines" / "act-tiny.toml"),
        "--no-progress",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("trained") == 1  # rank 0 only
    assert json.loads((run / "config.json").read_text())["world_size"] == 2
    steps = [int(line.split(",")[1]) for line in (run / "log.csv").read_text().splitlines()[1:]]
    assert steps == [4, 8]  # 64 samples / (batch 8 x 2 ranks) per epoch
    checkpoint.load(run / "checkpoints" / "last.safetensors")


def test_training_is_seeded_whatever_the_worker_layout(tiny_store, tmp_path):
    """Same config and seed: identical weights with 0 or 2 (spawned, persistent) loader workers."""
    from safetensors.torch import load_file

    from xspine_model.training.train import train

    outs = []
    for workers in (0, 2):
        cfg = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, workers=workers))
        train(str(tiny_store), str(tmp_path / f"w{workers}"), cfg, progress=False)
        outs.append(load_file(str(tmp_path / f"w{workers}" / "checkpoints" / "last.safetensors")))
    assert outs[0].keys() == outs[1].keys() and all(torch.equal(outs[0][k], outs[1][k]) for k in outs[0])


def test_ddp_shards_are_even_and_cover_the_epoch():
    from xspine_model.training.train import _Shard

    shards = [list(_Shard(65, r, 2)) for r in (0, 1)]
    assert len(shards[0]) == len(shards[1]) == 33  # equal step counts: DDP's all-reduces pair up
    assert set(shards[0]) | set(shards[1]) == set(range(65))


def test_resume_continues_exactly_and_refuses_other_data(tiny_store, tmp_path):
    """1 epoch, then --resume to 2, gives the weights of a straight 2-epoch run; a resume
    onto a train split that changed since is refused."""
    from safetensors.torch import load_file

    from xspine_model.training.train import train

    one = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, epochs=1, schedule="constant"))
    two = dataclasses.replace(TINY, train=dataclasses.replace(TINY.train, epochs=2, schedule="constant"))
    train(str(tiny_store), str(tmp_path / "a"), two, progress=False)
    train(str(tiny_store), str(tmp_path / "b"), one, progress=False)
    train(str(tiny_store), str(tmp_path / "b"), two, resume=True, progress=False)
    a, b = (load_file(str(tmp_path / x / "checkpoints" / "last.safetensors")) for x in "ab")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert len((tmp_path / "b" / "log.csv").read_text().splitlines()) == 3
    with pytest.raises(checkpoint.CheckpointError, match="trained on dataset"):
        train(str(tiny_store), str(tmp_path / "b"), two, resume=True, episodes=["tiny-01/L1/left/0"], progress=False)


def test_eval_takes_acts_stop_rule_in_one_option_and_refuses_a_bad_one(tmp_path):
    from typer.testing import CliRunner

    from xspine_model.cli import _stop_rule, app

    assert _stop_rule("0.2,0.5,1") == (0.2, 0.5, 1) and _stop_rule("0,0,0") == (0.0, 0.0, 0)
    for bad in ("0.1,0.1", "0.1,0.1,1.5", "a,b,c", "-1,0,3", "0.1,0.1,3,4"):
        r = CliRunner().invoke(
            app, ["eval", "none", "--store", "none", "--out", str(tmp_path / "e.parquet"), "--stop", bad]
        )
        assert r.exit_code == 1 and "--stop MM,DEG,K" in r.output and "\n" not in r.output.strip(), (bad, r.output)
