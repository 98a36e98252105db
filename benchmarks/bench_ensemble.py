"""ACT's temporal ensembling swept on the val split: the weight m of exp(-m i) and open-loop chunks.

With increments as actions and m = 0.01 (ACT's value), every one of the H chunks that cover a
step weighs about alike, so the newest image steers about 1 / H of each executed move. A larger
m favours the older predictions more (i = 0 is the oldest, as in ACT); a negative m favours the
newer ones (m = -1: the newest of 20 holds 63 % of the weight), which ACT did not try:

- ``m`` in ``--m`` (default 0.01, 0.1, 1, -0.1, -1): queried every step, ensembled;
- ``open``: queried every H steps, each chunk executed open loop (no ensembling).

Every setting is graded on the same seeded cases (the split's trajectories x ``--repeats``).
Resumable: each setting's table is OUT/NAME.parquet, continued where it stopped; OUT/ensemble.md
summarises every setting of the run and split in OUT, so a sweep may be run in parts.

    XSPINE_THREADS=1 python benchmarks/bench_ensemble.py runs/act-landmarks --store STORE \\
        --split val --repeats 1 --out benchmarks/out/ensemble
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pyarrow.parquet as pq

from xspine_data.threads import cap_threads
from xspine_model.evaluation.evaluate import evaluate, make_policy
from xspine_model.evaluation.report import load, markdown, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="an ACT run folder or checkpoint")
    ap.add_argument("--store", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--m", default="0.01,0.1,1,-0.1,-1", help="comma-separated ensembling weights")
    ap.add_argument("--out", default="benchmarks/out/ensemble")
    a = ap.parse_args()
    cap_threads()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    horizon = make_policy(None, a.run).horizon
    settings = {f"m-{m}": {"m": float(m)} for m in a.m.split(",") if m}
    settings["open"] = {"query_every": horizon}
    for name, kw in settings.items():
        path = out / f"{name}.parquet"
        params = {"run": a.run, "split": a.split, "repeats": a.repeats, **kw}
        evaluate(a.store, None, split=a.split, run=a.run, repeats=a.repeats, out=str(path), resume=True, params=params,
                 **kw)  # fmt: skip
        print(f"{name}: done", flush=True)
    table = summary(load(_tables_of(out, a.run, a.split, a.repeats)))
    text = markdown(table[["n", "acceptable %", "complete %", "entry mm", "angle deg", "not inserted %"]])
    (out / "ensemble.md").write_text(text + "\n")
    print(text)


def _tables_of(out: Path, run: str, split: str, repeats: int) -> list[str]:
    """The settings' tables in ``out`` written for ``run`` on ``split`` (by any earlier part of the sweep)."""
    paths = []
    for path in sorted(out.glob("*.parquet")):
        meta = pq.read_schema(path).metadata or {}
        params = json.loads(meta.get(b"xspine.params", b"{}"))
        if (params.get("run"), params.get("split"), params.get("repeats")) == (run, split, repeats):
            paths.append(str(path))
    return paths


if __name__ == "__main__":
    main()
