"""ACT's own stop swept on one rollout per case: which rule ends a rollout best, chosen on val.

Each case (the split's trajectories x ``--repeats``, seeded as ``xspine-model eval`` seeds
them) is rolled out once with ACT's stop off (``stop_steps = 0``), to the step budget. A stop
rule only truncates a rollout (ACT's state, the ensembler and the motion never depend on it),
so the pose where each rule would have ended it is one of that rollout's poses: the pose after
the k-th executed insertion action in a row that moved the tip at most ``mm`` and turned it at
most ``deg``. Each rule's pose is graded as ``eval`` grades (``evaluate``'s ``grade_at``), and so
is the budget's end (the row "none": no stop). One long rollout per case grades every rule.

No rule reads the plan or the pose to stop: the rules read ACT's executed actions, which a
robot knows; the plan only grades. One reference row does read them, labelled "oracle": the
first pose whose tip reached the planned depth, where rollouts before 2026-12-24 stopped a
policy without its own stop (the figures before that date were credited with it).

    XSPINE_THREADS=2 python benchmarks/bench_stop.py runs/dagger/round-1 --store STORE --split val \\
        --repeats 3 --mm 0.05,0.1,0.2,0.4 --deg 0.1,0.5 --k 1,2,3,5 --out benchmarks/out/stop-val
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd

from xspine_data.motion import INSERTION
from xspine_data.threads import cap_threads
from xspine_model.evaluation.evaluate import evaluate, make_policy
from xspine_model.evaluation.grading import COMPLETE_MM
from xspine_model.policies.act.sightings import standing


def stop_step(actions: np.ndarray, mm: float, deg: float, k: int) -> int | None:
    """The number of actions executed before the rule (k standing insertion actions in a row) ends
    the rollout: the index after the k-th, or None when it never fires. actions (T, 11)."""
    run = 0
    for i, a in enumerate(actions):
        run = run + 1 if standing(a, mm, deg) else 0
        if run >= k:
            return i + 1
    return None


def oracle_step(poses: np.ndarray, actions: np.ndarray, plan) -> int | None:
    """Where the rollout's old stop for policies without one would have ended it: the number of
    actions executed when the insertion (an executed insertion action, then on) first put the tip
    at the planned depth along the planned axis. poses (T + 1, 4, 4), actions (T, 11)."""
    length = float(np.linalg.norm(plan.target - plan.entry))
    inserting = False
    for i, a in enumerate(actions):
        inserting = inserting or a[7 + INSERTION] == 1.0
        if inserting and (poses[i + 1][:3, 3] - plan.entry) @ plan.axis >= length - 1e-6:
            return i + 1
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="an ACT run folder or checkpoint")
    ap.add_argument("--store", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mm", default="0.05,0.1,0.2,0.4", help="comma-separated stop_mm")
    ap.add_argument("--deg", default="0.1,0.5", help="comma-separated stop_deg")
    ap.add_argument("--k", default="1,2,3,5", help="comma-separated stop_steps")
    ap.add_argument("--limit", type=int, default=None, help="the first N trajectories only")
    ap.add_argument("--out", default="benchmarks/out/stop")
    a = ap.parse_args()
    cap_threads()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    policy = make_policy(None, a.run)
    if policy.cfg.kind != "act":
        raise SystemExit(f"{a.run}: a {policy.cfg.kind} run; the sweep is of ACT's stop")
    policy.cfg = dataclasses.replace(policy.cfg, stop_steps=0)  # never stops: every rule is read off afterwards
    rules = [
        (float(mm), float(deg), int(k))
        for mm, deg, k in itertools.product(a.mm.split(","), a.deg.split(","), a.k.split(","))
    ]
    executed: list[np.ndarray] = []
    told = policy.executed
    policy.executed = lambda action: executed.append(np.asarray(action, float).copy()) or told(action)
    graded: list[dict] = []

    def on_rollout(row, res, grade_at, plan):
        acts = np.stack(executed) if executed else np.zeros((0, 11))
        executed.clear()
        case = {"subject": row["subject"], "level": row["level"], "side": row["side"], "repeat": row["repeat"]}
        graded.append({**case, "rule": "none", "steps": res.steps, "stopped": False, **_kept(grade_at(res.final_pose))})
        s = oracle_step(res.poses, acts, plan)
        pose = res.poses[s] if s is not None else res.final_pose
        graded.append({**case, "rule": "oracle (the planned depth)", "steps": s if s is not None else res.steps,
                       "stopped": s is not None, **_kept(grade_at(pose))})  # fmt: skip
        for mm, deg, k in rules:
            s = stop_step(acts, mm, deg, k)
            pose = res.poses[s] if s is not None else res.final_pose
            g = grade_at(pose)
            name = f"mm={mm:g},deg={deg:g},k={k}"
            graded.append({**case, "rule": name, "steps": s if s is not None else res.steps, "stopped": s is not None,
                           **_kept(g)})  # fmt: skip

    evaluate(a.store, None, split=a.split, repeats=a.repeats, policy=policy, on_rollout=on_rollout, limit=a.limit,
             out=str(out / "none.parquet"), params={"run": a.run, "split": a.split, "stop_steps": 0})  # fmt: skip
    df = pd.DataFrame(graded)
    df.to_parquet(out / "stop.parquet")
    table = summarise(df)
    text = table.to_string(float_format=lambda v: f"{v:.1f}")
    (out / "stop.md").write_text(text + "\n")
    (out / "stop.json").write_text(json.dumps({"run": a.run, "split": a.split, "repeats": a.repeats}, indent=1))
    print(text)


def _kept(g: dict) -> dict:
    return {k: g[k] for k in ("grade", "acceptable", "inserted", "complete", "depth_error_mm", "entry_mm", "angle_deg")}


def summarise(df: pd.DataFrame) -> pd.DataFrame:
    """Per rule: n, acceptable %, complete %, overshoot % (inserted, > ``COMPLETE_MM`` past the
    planned depth), short % (inserted, > ``COMPLETE_MM`` short), stopped % (the rule fired before
    the budget), mean steps."""
    d = df.assign(
        overshoot=df.inserted & (df.depth_error_mm > COMPLETE_MM),
        short=df.inserted & (df.depth_error_mm < -COMPLETE_MM),
    )
    g = d.groupby("rule", sort=False)
    return pd.DataFrame(
        {
            "n": g.size(),
            "acceptable %": g.acceptable.mean() * 100,
            "complete %": g.complete.mean() * 100,
            "overshoot %": g.overshoot.mean() * 100,
            "short %": g.short.mean() * 100,
            "not inserted %": (1 - g.inserted.mean()) * 100,
            "stopped %": g.stopped.mean() * 100,
            "steps": g.steps.mean(),
        }
    ).sort_values(["complete %", "acceptable %"], ascending=False)


if __name__ == "__main__":
    main()
