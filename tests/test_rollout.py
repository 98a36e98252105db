"""Temporal ensembling, and closed-loop rollouts of the reference policies on the tiny store."""

from pathlib import Path

import numpy as np
import pytest

from xspine_model.ensemble import TemporalEnsembler, harden, offline


@pytest.mark.parametrize("every", [1, 3])
def test_online_ensembling_equals_the_offline_formula(every):
    rng = np.random.default_rng(0)
    h, steps, m = 8, 30, 0.05
    chunks = {q: rng.normal(size=(h, 11)) for q in range(0, steps, every)}
    ens = TemporalEnsembler(h, m)
    for t in range(steps):
        if t in chunks:
            ens.add(chunks[t])
        assert np.allclose(ens.pop(), offline(chunks, t, m), atol=1e-12)


def test_chunks_longer_than_the_horizon_are_cut_alike():
    rng = np.random.default_rng(1)
    chunks = {q: rng.normal(size=(12, 11)) for q in range(20)}
    ens = TemporalEnsembler(5, 0.1)
    for t in range(20):
        ens.add(chunks[t])
        assert np.allclose(ens.pop(), offline(chunks, t, 0.1, horizon=5), atol=1e-12)
    assert not np.allclose(offline(chunks, 10, 0.1, horizon=5), offline(chunks, 10, 0.1))


def test_a_rollout_of_zero_steps_takes_none():
    from xspine_model.rollout import Target, rollout

    class Never:
        horizon = 4

        def chunk(self, *a):
            raise AssertionError("queried")

    z = np.zeros(3)
    tgt = Target("s/L1/left", "left", z, np.array([0.0, 0.0, 30.0]), np.array([1.0, 0.0, 0.0]), z, np.array([0.0, 1.0, 0.0]))
    res = rollout(None, ("ap",), Never(), np.eye(4), tgt, steps=0)
    assert res.steps == 0 and len(res.poses) == 1 and not res.reached_depth


def test_older_predictions_weigh_more_and_flags_are_hardened():
    chunks = {0: np.zeros((4, 11)), 1: np.ones((4, 11))}
    a = offline(chunks, 1, 0.5)  # weights 1 (oldest) and exp(-0.5)
    assert np.allclose(a, np.exp(-0.5) / (1 + np.exp(-0.5)))
    soft = np.zeros(11)
    soft[7:10] = [0.2, 0.5, 0.3]
    soft[10] = 0.7
    hard = harden(soft)
    assert list(hard[7:10]) == [0.0, 1.0, 0.0] and hard[10] == 1.0 and harden(soft, side=0)[10] == 0.0
    with pytest.raises(RuntimeError, match="covering the current step"):
        TemporalEnsembler(4).pop()


def test_expert_rollouts_grade_a_and_noisy_experts_get_worse(tiny_store):
    """The scripted expert through the simulator and the grader: every rollout grade A,
    reaching the planned depth; entry offsets of k mm: acceptance falls with k."""
    from xspine_model.evaluate import evaluate

    rows = evaluate(str(tiny_store), "expert", split="all")
    assert len(rows) >= 6 and all(r["grade"] == "A" and r["reached_depth"] and r["inserted"] for r in rows)
    assert max(r["entry_mm"] for r in rows) < 0.3 and max(r["angle_deg"] for r in rows) < 0.01
    assert all(r["post_insertion_updates"] == 0 for r in rows)
    acceptance = [np.mean([r["acceptable"] for r in evaluate(str(tiny_store), f"noisy-expert:{k}", split="all")]) for k in (0, 3, 6)]
    assert acceptance[0] == 1.0 and acceptance[0] >= acceptance[1] >= acceptance[2] and acceptance[2] < 0.7
    centre = evaluate(str(tiny_store), "expert", split="all", init="center", limit=2)
    assert all(r["grade"] == "A" and r["init"] == "center" for r in centre)


def test_eval_cli_writes_the_table_for_expert_and_act(tiny_store, tmp_path):
    import pandas as pd
    from typer.testing import CliRunner

    from xspine_model.cli import app

    runner = CliRunner()
    out = tmp_path / "expert.parquet"
    r = runner.invoke(app, ["eval", "--store", str(tiny_store), "--policy", "expert", "--split", "all", "--limit", "2", "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "acceptable 100.0 %" in r.output
    df = pd.read_parquet(out)
    cols = {"run", "checkpoint_digest", "split", "subject", "dataset", "level", "side", "init", "inputs", "seed", "grade", "breach_mm",
            "breach_direction", "inserted", "entry_mm", "angle_deg", "steps", "post_insertion_updates"}
    assert cols <= set(df.columns) and len(df) == 2 and str(df["grade"].dtype) == "category"
    r = runner.invoke(app, ["eval", "--store", str(tiny_store), "--policy", "act", "--split", "all", "--out", str(tmp_path / "x.parquet")])
    assert r.exit_code == 1 and "needs a RUN" in r.output
    r = runner.invoke(app, ["eval", "--store", str(tiny_store), "--policy", "expert", "--split", "test", "--out", str(tmp_path / "x.parquet")])
    assert r.exit_code == 1 and "no accepted trajectories in split 'test'" in r.output  # the tiny store has no test subject
    run = tmp_path / "run"
    assert runner.invoke(app, ["train", "--store", str(tiny_store), "--out", str(run), "--config", str(Path(__file__).resolve().parents[1] / "pipelines" / "act-tiny.toml"), "--no-progress"]).exit_code == 0
    r = runner.invoke(app, ["eval", str(run), "--store", str(tiny_store), "--policy", "act", "--split", "all", "--limit", "1", "--out", str(tmp_path / "act.parquet"), "--no-progress"])
    assert r.exit_code == 0, r.output
    row = pd.read_parquet(tmp_path / "act.parquet").iloc[0]
    assert row["policy"] == "act" and row["checkpoint_digest"] and row["inputs"] == "ap,lat,ap-crop,lat-crop"
