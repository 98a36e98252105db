"""Temporal ensembling, and closed-loop rollouts of the reference policies on the tiny store."""

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from xspine_model.policies.ensemble import TemporalEnsembler, harden, offline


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
    from xspine_data.episode_scene import Target
    from xspine_model.evaluation.rollout import rollout

    class Never:
        horizon = 4

        def reset(self):
            pass

        def chunk(self, *a):
            raise AssertionError("queried")

    z = np.zeros(3)
    tgt = Target(
        "s/L1/left", "left", z, np.array([0.0, 0.0, 30.0]), np.array([1.0, 0.0, 0.0]), z, np.array([0.0, 1.0, 0.0])
    )
    res = rollout(None, ("ap",), Never(), np.eye(4), tgt, steps=0)
    assert res.steps == 0 and len(res.poses) == 1 and not res.reached_depth


def test_a_rollout_ensembles_with_the_policys_own_m_unless_told_another(monkeypatch):
    """A policy whose chunk queried at step q moves q + 1 mm along x at every one of its steps: the
    step the rollout executes at t is then the ensembled mean of 1 .. t + 1 that ``offline`` gives."""
    import xspine_model.evaluation.rollout as ro

    monkeypatch.setattr(ro, "observe", lambda *a, **k: np.zeros((1, 4, 4)))

    class Counting:
        horizon, views = 4, ("ap",)

        def __init__(self, m=None):
            if m is not None:
                self.ensemble_m = m

        def reset(self):
            pass

        def chunk(self, obs):
            out = np.zeros((4, 11))
            out[:, 0], out[:, 7] = obs.t + 1.0, 1.0
            return out

    def moves(policy, m=None):
        res = ro.rollout(None, ("ap",), policy, np.eye(4), None, steps=6, m=m, side="left")
        return np.diff(res.poses[:, 0, 3])

    chunks = {q: np.full((4, 11), q + 1.0) for q in range(6)}
    for m in (-1.0, 0.01, 2.0):
        want = [offline(chunks, t, m)[0] for t in range(6)]
        assert np.allclose(moves(Counting(m)), want)
        assert np.allclose(moves(Counting(0.5), m=m), want)  # told another
    assert np.allclose(moves(Counting()), [offline(chunks, t, 0.01)[0] for t in range(6)])  # none: ACT's
    assert not np.allclose(moves(Counting(-1.0)), moves(Counting(2.0)))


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
    from xspine_model.evaluation.evaluate import evaluate

    rows = evaluate(str(tiny_store), "expert", split="all")
    assert len(rows) >= 6 and all(r["grade"] == "A" and r["reached_depth"] and r["inserted"] for r in rows)
    assert max(r["entry_mm"] for r in rows) < 0.3 and max(r["angle_deg"] for r in rows) < 0.01
    assert all(r["post_insertion_updates"] == 0 for r in rows)
    # a shot at every step it took, and one at the step its script ran out (it saw it, then stopped)
    assert all(r["shots"] == r["steps"] + 1 and r["images"] == r["shots"] * len(r["inputs"].split(",")) for r in rows)
    per_shot = [r["dap_gycm2"] / r["shots"] for r in rows]
    assert min(per_shot) > 0 and all(r["kar_mgy"] > 0 for r in rows)
    # complete: at the planned target (the expert stops at the planned depth, within the 1 mm step)
    assert all(r["complete"] and abs(r["depth_error_mm"]) < 1.0 and r["target_mm"] < 1.0 for r in rows)
    acceptance = [
        np.mean([r["acceptable"] for r in evaluate(str(tiny_store), f"noisy-expert:{k}", split="all")])
        for k in (0, 3, 6)
    ]
    assert acceptance[0] == 1.0 and acceptance[0] >= acceptance[1] >= acceptance[2] and acceptance[2] < 0.7
    centre = evaluate(str(tiny_store), "expert", split="all", init="center", limit=2)
    assert all(r["grade"] == "A" and r["init"] == "center" for r in centre)


def test_a_shot_budget_ends_a_rollout_and_a_policy_may_act_without_a_new_shot(monkeypatch):
    """The rollout renders views only for the shots a policy asks for (``wants_shot``), hands it an
    observation without images otherwise, and ends where it stands at the first shot past the budget."""
    import xspine_model.evaluation.rollout as ro
    from xspine_data.episode_scene import Target

    rendered = []
    monkeypatch.setattr(ro, "observe", lambda *a, **k: rendered.append(1) or np.zeros((1, 4, 4)))

    class EveryThird:
        horizon, done = 1, False

        def reset(self):
            self.t, self.seen = 0, []

        def executed(self, a):
            self.t += 1

        @property
        def wants_shot(self):
            return self.t % 3 == 0

        def chunk(self, obs):
            self.seen.append(obs.images is not None)
            a = np.zeros((1, 11))
            a[0, 0], a[0, 7] = 1.0, 1.0  # 1 mm along x, navigating
            return a

    z = np.zeros(3)
    tgt = Target("s/L1/left", "left", z, np.array([0.0, 0.0, 30.0]), np.array([0.0, 0.0, 1.0]), z, np.eye(3)[1])
    p = EveryThird()
    res = ro.rollout(None, ("ap",), p, np.eye(4), tgt, steps=10)
    assert res.steps == 10 and res.shots == 4 == len(rendered) and not res.out_of_shots
    assert p.seen == [t % 3 == 0 for t in range(10)]
    rendered.clear()
    res = ro.rollout(None, ("ap",), p, np.eye(4), tgt, steps=10, shots=2)
    assert res.out_of_shots and res.shots == 2 == len(rendered) and res.steps == 6  # the third shot was at step 6
    assert res.final_pose[0, 3] == pytest.approx(6.0)


def test_the_experts_phase_schedule_takes_a_shot_a_phase(tiny_store):
    """The expert's ``phases`` schedule: one shot at the start and one where each later phase begins
    (3 with navigation, orientation and insertion), its motion unchanged (grade A, complete)."""
    from xspine_model.evaluation.evaluate import evaluate

    rows = evaluate(str(tiny_store), "expert", split="all", limit=3, shot_mode="checks")
    assert all(r["shots"] == 3 and r["grade"] == "A" and r["complete"] for r in rows)
    assert all(r["policy"] == "expert@phases" for r in rows)
    every = evaluate(str(tiny_store), "expert", split="all", limit=3)
    assert [r["steps"] for r in every] == [r["steps"] for r in rows]
    assert all(e["dap_gycm2"] / e["shots"] == pytest.approx(r["dap_gycm2"] / r["shots"]) for e, r in zip(every, rows))


def test_a_budget_is_the_unlimited_rollout_cut(tiny_store):
    """What ``benchmarks/bench_shots.py`` rests on: a rollout under a budget of b shots is graded as the
    unlimited rollout's pose at the step it asked for shot b + 1 (a policy does not know its budget)."""
    from xspine_model.evaluation.evaluate import evaluate

    cut = []

    def third_shot(row, res, grade_at, plan):
        cut.append(grade_at(res.poses[res.shot_steps[2]]))

    evaluate(str(tiny_store), "expert", split="all", limit=3, shot_mode="checks", on_rollout=third_shot)
    budget = evaluate(str(tiny_store), "expert", split="all", limit=3, shot_mode="checks", shots=2)
    assert all(r["out_of_shots"] and r["shots"] == 2 for r in budget)
    for r, c in zip(budget, cut, strict=True):
        assert (r["grade"], r["inserted"]) == (c["grade"], c["inserted"])
        assert r["depth_mm"] == pytest.approx(c["depth_mm"]) and r["angle_deg"] == pytest.approx(c["angle_deg"])


def test_a_policy_that_never_stops_runs_to_the_budget_and_is_graded_past_the_target(tiny_store, monkeypatch):
    """Nothing but the policy and the budget ends a rollout: a policy that replays the expert and
    then keeps inserting at the expert's last pace (never done) runs every step of the budget,
    and is graded where it ends, as far past the target as its extra moves carried it."""
    import xspine_model.evaluation.evaluate as ev
    from xspine_data.motion import INSERTION
    from xspine_model.evaluation.rollout import ExpertPolicy

    class Overrun(ExpertPolicy):
        name = "overrun"
        done = False  # a learned policy that never says it is done
        gos: list = []  # each rollout's repeated move

        def script(self, *a):
            super().script(*a)
            self.gos.append(self.actions[-2])

        def chunk(self, obs):
            out = super().chunk(obs)
            go = self.actions[-2]  # the expert's last move, an insertion along the shaft
            assert go[7 + INSERTION] == 1.0 and go[6] > 0
            out[max(0, len(self.actions) - 1 - obs.t) :] = go  # its stop replaced by more of the same
            return out

    budget = 160
    expert = ev.evaluate(str(tiny_store), "expert", split="all", max_steps=budget, limit=3)
    stub = Overrun()
    monkeypatch.setattr(ev, "make_policy", lambda spec, run, *mode: stub)
    rows = ev.evaluate(str(tiny_store), None, split="all", max_steps=budget, limit=3)
    assert len(rows) == len(expert) == len(stub.gos) == 3
    for r, e, go in zip(rows, expert, stub.gos):
        assert e["steps"] < budget and e["complete"]  # the expert's script ends it at the target
        extra = budget - e["steps"]
        assert r["steps"] == budget and r["reached_depth"] and r["post_insertion_updates"] == 0
        # the extra moves (the last move's shaft translation dp_z + dd, on the axis) are the overshoot
        assert abs(r["depth_error_mm"] - e["depth_error_mm"] - extra * (go[2] + go[6])) < 0.5
        assert r["depth_error_mm"] > 5.0 and not r["complete"]


def test_eval_cli_writes_the_table_for_expert_and_act(tiny_store, tmp_path):
    import pandas as pd
    from typer.testing import CliRunner

    from xspine_model.cli import app

    runner = CliRunner()
    out = tmp_path / "expert.parquet"
    r = runner.invoke(
        app,
        [
            "eval",
            "--store",
            str(tiny_store),
            "--policy",
            "expert",
            "--split",
            "all",
            "--limit",
            "2",
            "--out",
            str(out),
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "acceptable 100.0 %" in r.output and "complete 100.0 %" in r.output
    df = pd.read_parquet(out)
    cols = {
        "run",
        "checkpoint_digest",
        "split",
        "subject",
        "dataset",
        "level",
        "side",
        "init",
        "inputs",
        "seed",
        "grade",
        "breach_mm",
        "breach_direction",
        "inserted",
        "entry_mm",
        "angle_deg",
        "steps",
        "post_insertion_updates",
    }
    assert cols <= set(df.columns) and len(df) == 2 and str(df["grade"].dtype) == "category"
    assert list(df.grade.cat.categories) == list("ABCDE") and df.level.cat.ordered
    meta = pq.read_schema(out).metadata
    store_generation = pq.read_schema(Path(tiny_store) / "manifests" / "trajectories.parquet").metadata
    assert meta[b"xspine.store"].decode() == str(tiny_store)
    assert meta[b"xspine.generation"] == store_generation[b"xspine.generation"]
    r = runner.invoke(
        app,
        ["eval", "--store", str(tiny_store), "--policy", "act", "--split", "all", "--out", str(tmp_path / "x.parquet")],
    )
    assert r.exit_code == 1 and "needs a run folder or checkpoint. [RUN]" in r.output
    r = runner.invoke(
        app,
        [
            "eval",
            "--store",
            str(tiny_store),
            "--policy",
            "expert",
            "--split",
            "test",
            "--out",
            str(tmp_path / "x.parquet"),
        ],
    )
    assert (
        r.exit_code == 1 and "no accepted trajectories in split 'test'" in r.output
    )  # the tiny store has no test subject
    run = tmp_path / "run"
    assert (
        runner.invoke(
            app,
            [
                "train",
                "--store",
                str(tiny_store),
                "--out",
                str(run),
                "--config",
                str(Path(__file__).resolve().parents[1] / "pipelines" / "act-tiny.toml"),
                "--no-progress",
            ],
        ).exit_code
        == 0
    )
    r = runner.invoke(
        app,
        [
            "eval",
            str(run),
            "--store",
            str(tiny_store),
            "--policy",
            "act",
            "--split",
            "all",
            "--limit",
            "1",
            "--out",
            str(tmp_path / "act.parquet"),
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    row = pd.read_parquet(tmp_path / "act.parquet").iloc[0]
    assert row["policy"] == "act" and row["checkpoint_digest"] and row["inputs"] == "ap,lat,ap-crop,lat-crop"


def test_rollout_frames_are_the_stored_frames_and_replay_starts_where_episodes_did(tiny_store, monkeypatch):
    """--replay rolls out from each stored episode's own start and views; the rollout's
    images (quantised and clipped as stored) equal the stored ones, frame for frame."""
    import xspine_model.evaluation.evaluate as evaluate
    from xspine_data.dataset import Episodes

    seen = {}

    class Recorder:
        name, horizon, views = "recorder", 1, ("ap", "lat", "ap-crop", "lat-crop")

        def reset(self):
            pass

        def chunk(self, obs):
            if obs.t == 0:
                seen.setdefault("frames", []).append(obs.images)
            a = np.zeros((1, 11))
            a[0, 7] = 1.0
            return a

    monkeypatch.setattr(evaluate, "make_policy", lambda spec, run, *mode: Recorder())
    rows = evaluate.evaluate(str(tiny_store), None, split="all", run="x", replay=True, max_steps=1)
    eps = Episodes(tiny_store)
    assert len(rows) == len(eps) and all(r["init"] == "replay" for r in rows)
    by_traj = {(r["trajectory"], r["repeat"]): i for i, r in enumerate(rows)}
    for eid, e in eps.rows.items():
        stored = eps.open(eid).images_at(0)
        got = seen["frames"][by_traj[(e["trajectory"], e["repeat"])]]
        assert got.dtype == np.float32 and np.array_equal(got, stored), eid


def test_observed_images_are_clipped_like_stored_ones():
    """-ln(I/I0) beyond 16 (end-on steel reaches about 33) is clipped as the uint16 store clips it."""
    from xspine_data.scenes import observe
    from xspine_data.sim.quantise import IMAGE_SCALE, dequantise, quantise

    class Flat:
        def render(self, pose, rng=None):
            return {"ap": np.array([[0.0, 1.0 / 3.0], [16.5, 33.0]], np.float32)}

    img = observe(Flat(), None, ("ap",))[0]
    assert img[1, 0] == img[1, 1] == np.float32(65535 / IMAGE_SCALE)  # 16.5 and 33 both clip as stored
    assert (
        img[0, 1] == np.float32(1365 / IMAGE_SCALE) == dequantise(quantise(np.float32(1.0 / 3.0)))
    )  # the store's rounding


def test_eval_step_budget_and_resume(tiny_store, tmp_path, monkeypatch):
    """1.5 T steps by default, --max-steps otherwise; the table is written after every
    rollout, and --resume keeps the finished rows and runs only the rest."""
    import pandas as pd
    import pyarrow.parquet as pq

    import xspine_model.evaluation.evaluate as evaluate
    from xspine_data.errors import InputError

    out = tmp_path / "e.parquet"
    params = {"policy": "expert", "limit": 3}
    rows = evaluate.evaluate(str(tiny_store), "expert", split="all", limit=3, out=str(out), params=params)
    t = evaluate.store_settings(__import__("xspine_data.store", fromlist=["Store"]).Store(tiny_store))[1].steps
    assert all(r["max_steps"] == (3 * t) // 2 and r["steps"] == t - 1 for r in rows)
    assert len(pd.read_parquet(out)) == 3
    # an interrupted run: only the first row made it to disk
    first = pq.read_table(out).slice(0, 1)
    pq.write_table(first, out)
    calls = []
    real = evaluate.rollout
    monkeypatch.setattr(evaluate, "rollout", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = evaluate.evaluate(str(tiny_store), "expert", split="all", limit=3, out=str(out), resume=True, params=params)
    assert len(calls) == 2 and len(again) == 3 and again[0]["seconds"] == first.column("seconds")[0].as_py()
    with pytest.raises(InputError, match="other settings"):
        evaluate.evaluate(
            str(tiny_store),
            "expert",
            split="all",
            limit=2,
            out=str(out),
            resume=True,
            params={"policy": "expert", "limit": 2},
        )
    # a table of an earlier xspine (no complete-insertion columns) is not resumed into a mixed table
    pq.write_table(first.drop_columns(["complete", "target_mm", "depth_error_mm"]), out)
    with pytest.raises(InputError, match="lacks target_mm, depth_error_mm, complete"):
        evaluate.evaluate(str(tiny_store), "expert", split="all", limit=3, out=str(out), resume=True, params=params)
    short = evaluate.evaluate(str(tiny_store), "expert", split="all", limit=1, max_steps=5)
    assert short[0]["steps"] == 5 and short[0]["max_steps"] == 5 and short[0]["phase_reached"] == "navigation"
    assert not short[0]["inserted"] and not short[0]["complete"] and short[0]["depth_error_mm"] < -5.0


def test_an_empty_selection_says_what_the_store_holds():
    from xspine_model.evaluation.evaluate import _no_trajectories

    rows = [{"accepted": True, "dataset": "demo", "split": s} for s in ("train", "train", "val")]
    rows.append({"accepted": False, "dataset": "demo", "split": "test"})
    msg = _no_trajectories(rows, "test", None)
    assert "train 2, val 1" in msg and "splits stage" not in msg
    unsplit = [dict(r, split="") for r in rows]
    assert "before the splits stage" in _no_trajectories(unsplit, "test", None)
    assert "none accepted" in _no_trajectories(rows, "test", "other")


def test_eval_with_a_missing_run_fails_before_it_reads_the_store(tmp_path):
    from typer.testing import CliRunner

    from xspine_model.cli import app

    nowhere = tmp_path / "no-store"  # were the store read first, the error would name it
    r = CliRunner().invoke(
        app, ["eval", str(tmp_path / "no-run"), "--store", str(nowhere), "--out", str(tmp_path / "e.parquet")]
    )
    assert r.exit_code == 1 and "no-run, which does not exist" in r.output and "[RUN]" in r.output
    assert "no-store" not in r.output and not nowhere.exists()
