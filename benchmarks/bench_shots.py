"""Shots against completeness and dose: the shot budget swept for each policy on one rollout per case.

The rollout ends a policy where it stands at the first shot it asks for past the budget
(``evaluation.rollout``). A policy that does not plan with its budget (every one but the landmark
policy's and ACT's check shots) then behaves alike under every budget until that shot: its rollout under a
budget of N shots is the unlimited rollout cut at the step where it asked for shot N + 1, graded
at the pose it stood at then. So one unlimited rollout per case grades every budget
(``evaluate``'s ``grade_at``; ``test_a_budget_is_the_unlimited_rollout_cut`` checks this against
rollouts run under the budget). The check shots plan with what is left (``Observation.shots_left``:
with none left the landmark policy ends a phase on its estimate alone, ACT finishes its chunk), so
they are rolled out under each budget.
Each case is seeded as ``xspine-model eval`` seeds it, so every policy meets the same cases.

Policies (each optional): the landmark run with a shot at every step and with its check shots
(``--shot-mode checks``), the ACT run with a shot at every query (``--act-every``: a query every N
steps, its chunk executed open-loop in between) and with its check shots (its chunk's predicted
phase ends), and the reference policies at every step and on their phase schedule.

    XSPINE_THREADS=2 python benchmarks/bench_shots.py --store STORE --split val \\
        --landmarks runs/landmarks --act runs/act --out benchmarks/out/shots-val --figure docs/shots-val.png

Writes ``shots.parquet`` (one row per policy and budget), ``rollouts.parquet`` (one row per policy,
budget and case: its level, grading, shots and dose) and ``shots.md`` to ``--out``, after each
policy; a rerun into the same ``--out`` keeps the policies already there (resumable).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from xspine_data.threads import cap_threads
from xspine_model.evaluation.evaluate import evaluate

BUDGETS = (1, 2, 3, 5, 8, 12, None)  # None: unlimited
#: the study's own point: a shot at each of ~200 steps, 68.5 % acceptable on held-out synthetic cases
STUDY = {"shots": 200, "acceptable %": 68.5}


def sweep(store: str, split: str, name: str, spec: str | None, run: str | None, mode: str, repeats: int,
          seed: int, limit: int | None, stop=None, every: int = 1, budgets=BUDGETS) -> tuple:  # fmt: skip
    """One policy's rows: per budget n, acceptable %, complete %, not inserted %, out of shots %, the
    median and mean shots taken and the mean dose (DAP mGy cm^2, K_a,r mGy) a rollout. The check
    shots (``mode`` checks of a trained run) are rolled out under each budget, the rest once.
    Returns (those rows, the rollouts: one row per case and budget)."""
    graded: dict = {b: [] for b in budgets}
    kw = dict(run=run, seed=seed, repeats=repeats, limit=limit, shot_mode=mode, stop=stop, query_every=every)
    if mode == "checks" and run is not None:  # it plans with its budget: one eval per budget
        for b in budgets:
            for row in evaluate(store, spec, split, shots=b, **kw):
                graded[b].append(_graded(row, row["shots"], row["out_of_shots"], row))
        return _rows(name, graded)

    def on_rollout(row, res, grade_at, plan):
        for b in budgets:
            if b is None or res.shots <= b:
                graded[b].append(_graded(row, res.shots, False, row))
            else:  # it asked for shot b + 1 at step shot_steps[b], standing at poses[shot_steps[b]]
                graded[b].append(_graded(grade_at(res.poses[res.shot_steps[b]]), b, True, row))

    evaluate(store, spec, split, on_rollout=on_rollout, **kw)
    return _rows(name, graded)


def _graded(g: dict, shots: int, out: bool, row: dict) -> dict:
    """One rollout's figures under a budget: its grading ``g``, the shots taken, whether it ran out,
    and the dose of those shots (the row's dose a shot times the shots)."""
    per_shot = 1.0 / max(row["shots"], 1)
    return {
        **{k: row[k] for k in ("subject", "level", "side", "trajectory", "repeat")},
        "acceptable": g["acceptable"],
        "complete": g["complete"],
        "inserted": g["inserted"],
        "out_of_shots": out,
        "shots": shots,
        "dap": shots * row["dap_gycm2"] * per_shot,
        "kar": shots * row["kar_mgy"] * per_shot,
    }


def _rows(name: str, graded: dict) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(the policy's summary rows, one per budget; its rollouts under every budget)."""
    rows = []
    for b in graded:
        d = pd.DataFrame(graded[b])
        rows.append(
            {
                "policy": name,
                "budget": 0 if b is None else b,
                "n": len(d),
                "acceptable %": 100 * d.acceptable.mean(),
                "complete %": 100 * d.complete.mean(),
                "not inserted %": 100 * (1 - d.inserted.mean()),
                "out of shots %": 100 * d.out_of_shots.mean(),
                "median shots": float(np.median(d.shots)),
                "mean shots": float(d.shots.mean()),
                "DAP mGy cm2": 1e3 * d.dap.mean(),
                "K_a,r mGy": d.kar.mean(),
            }
        )
    each = [pd.DataFrame(graded[b]).assign(policy=name, budget=0 if b is None else b) for b in graded]
    return pd.DataFrame(rows), pd.concat(each, ignore_index=True)


def figure(table: pd.DataFrame, path: str, title: str) -> None:
    """Complete % and the dose-area product against the median shots a pedicle, one curve per policy
    (a marker per budget), the study's point beside them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110)
    for name, d in table.groupby("policy", sort=False):
        d = d.sort_values("mean shots")
        a.plot(d["median shots"], d["complete %"], "o-", label=name, ms=4)
        b.plot(d["median shots"], d["DAP mGy cm2"], "o-", label=name, ms=4)
    a.plot([STUDY["shots"]], [STUDY["acceptable %"]], "k*", ms=10, label="study (acceptable %, synthetic)")
    for ax, what in ((a, "complete % (acceptable, at the planned depth)"), (b, "dose-area product, mGy cm^2")):
        ax.set_xscale("log")
        ax.set_xlabel("bi-plane shots a pedicle (median)")
        ax.set_ylabel(what)
        ax.grid(alpha=0.3)
    b.set_yscale("log")
    a.set_ylim(0, 102)
    a.legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--landmarks", help="a landmark run: rolled out at every step and with its check shots")
    ap.add_argument("--act", help="an ACT run: a shot at every query (--act-every) and with its check shots")
    ap.add_argument("--act-stop", help="MM,DEG,K: ACT's stop in place of the run's own (as eval's --stop)")
    ap.add_argument("--act-every", default="1", help="query (and shot) intervals of ACT, comma-separated: its "
                    "chunks executed open-loop in between (at most its chunk length)")  # fmt: skip
    ap.add_argument("--budgets", default="1,2,3,5,8,12,0", help="shot budgets to sweep, comma-separated (0: unlimited)")
    ap.add_argument("--noisy", type=float, default=2.0, help="the noisy expert's offset, mm")
    ap.add_argument("--only", help="comma-separated policy names of the sweep to run (default: all)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--limit", type=int)
    ap.add_argument("--out", required=True)
    ap.add_argument("--figure")
    args = ap.parse_args()
    cap_threads()
    budgets = tuple(int(b) or None for b in args.budgets.split(","))
    todo = []
    if args.landmarks:
        todo += [("landmarks@checks", None, args.landmarks, "checks", None, 1)]
        todo += [("landmarks", None, args.landmarks, "every", None, 1)]
    if args.act:
        stop = None
        if args.act_stop:
            mm, deg, k = args.act_stop.split(",")
            stop = (float(mm), float(deg), int(k))
        todo.append(("act@checks", None, args.act, "checks", stop, 1))
        for q in (int(x) for x in args.act_every.split(",")):
            todo.append(("act" if q == 1 else f"act@every{q}", None, args.act, "every", stop, q))
    k = f"noisy-expert:{args.noisy:g}"
    todo += [(f"{k}@phases", k, None, "checks", None, 1), (k, k, None, "every", None, 1)]
    todo += [("expert@phases", "expert", None, "checks", None, 1)]
    if args.only:
        todo = [t for t in todo if t[0] in args.only.split(",")]
    from xspine_model.evaluation.report import markdown

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    # written as it goes, one policy at a time; a rerun keeps the policies already swept (delete to redo)
    def read(name):
        return pd.read_parquet(out / name) if (out / name).exists() else pd.DataFrame()

    table, each = read("shots.parquet"), read("rollouts.parquet")
    for name, spec, run, mode, stop, q in todo:
        if len(table) and name in set(table.policy):
            print(f"{name}: kept from {out / 'shots.parquet'}", flush=True)
            continue
        part, rolls = sweep(
            args.store, args.split, name, spec, run, mode, args.repeats, args.seed, args.limit, stop, q, budgets
        )
        print(part.round(2).to_string(index=False), flush=True)
        table, each = pd.concat([table, part], ignore_index=True), pd.concat([each, rolls], ignore_index=True)
        table.to_parquet(out / "shots.parquet")
        each.to_parquet(out / "rollouts.parquet")
        (out / "shots.md").write_text(markdown(table.set_index("policy")) + "\n")
    if args.figure:
        figure(table, args.figure, f"{Path(args.store).name} ({args.split}), {table.n.iloc[0]} rollouts a policy")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
