"""Scaling: build time against subjects and episodes, local pool vs Dask, and the no-op rebuild as the store grows.

Phantom subjects (two lumbar levels each, 4 episodes) through every stage
of a pipeline (default: pipelines/scale.toml: the tiny recipe's coarse
anatomy with the study's 200-step, four-view 256 px episodes, so the part
that grows with the dataset dominates; pass --pipeline for another). For each N in --subjects a fresh store is
built on the 2-worker local pool and then rebuilt with nothing to do; at
--compare subjects the same manifest is also built with 1 worker and on a
2-worker Dask LocalCluster, and the stores are checked to hold the same
object digests.

    python benchmarks/bench_scale.py [--subjects 1 2 4 8] [--compare 4] [--out benchmarks/out/scale.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def manifest(path: Path, n: int) -> Path:
    lines = ["subject,ct,seg,dataset,tags"]
    for i in range(n):
        lines.append(f'scale-{i:02d},"phantom:seed={100 + i},levels=L1-L2,inplane=1.2,slice=2.5",,scale,')
    path.write_text("\n".join(lines) + "\n")
    return path


def timed_build(man: Path, pipeline: str, store: Path, **where) -> tuple[float, dict]:
    from xspine_data.pipeline import build

    t = time.perf_counter()
    res = build(str(man), pipeline, str(store), **where)
    seconds = time.perf_counter() - t
    assert res.ok, res.record
    return seconds, res.record


def digests(store: Path) -> dict:
    from xspine_data.store import Store

    st = Store(store)
    return {f"{r.stage}/{r.key}": st.read_meta(r.stage, r.key)["digest"] for r in st.iter_objects()}


def store_mb(store: Path) -> float:
    return sum(p.stat().st_size for p in store.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument(
        "--compare", type=int, default=4, help="Subjects for the 1 vs 2 workers and pool vs Dask comparison (0: skip)."
    )
    ap.add_argument("--pipeline", default=str(REPO / "pipelines" / "scale.toml"))
    ap.add_argument("--out", default="benchmarks/out/scale.json")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="xspine-scale-"))
    out = {"benchmark": "build scaling", "pipeline": args.pipeline, "levels_per_subject": 2, "sweep": [], "compare": {}}
    try:
        for n in args.subjects:
            man = manifest(work / f"m{n}.csv", n)
            store = work / f"pool-{n}"
            cold, rec = timed_build(man, args.pipeline, store, workers=2)
            noop, again = timed_build(man, args.pipeline, store, workers=2)
            assert sum(len(s["built"]) for s in again["stages"].values()) == 0
            row = {
                "subjects": n,
                "units": sum(len(s["built"]) for s in rec["stages"].values()),
                "episodes": len(rec["stages"]["episodes"]["built"]),
                "stage_worker_s": {
                    k: round(sum(u["seconds"] for u in s["built"]), 1) for k, s in rec["stages"].items()
                },
                "build_s_2_workers": round(cold, 1),
                "noop_rebuild_s": round(noop, 3),
                "store_mb": round(store_mb(store), 1),
            }
            out["sweep"].append(row)
            print(json.dumps(row))
        if args.compare:
            n = args.compare
            man = manifest(work / f"m{n}.csv", n)
            ref = work / f"pool-{n}"
            if not ref.exists():
                timed_build(man, args.pipeline, ref, workers=2)
            one, _ = timed_build(man, args.pipeline, work / f"one-{n}", workers=1)
            two = next((r["build_s_2_workers"] for r in out["sweep"] if r["subjects"] == n), None)
            dask_s, _ = timed_build(
                man, args.pipeline, work / f"dask-{n}", scheduler="local:2"
            )  # cluster start included
            same = digests(ref) == digests(work / f"one-{n}") == digests(work / f"dask-{n}")
            out["compare"] = {
                "subjects": n,
                "pool_1_worker_s": round(one, 1),
                "pool_2_workers_s": two,
                "dask_local_cluster_2_workers_s": round(dask_s, 1),
                "identical_object_digests": same,
            }
            print(json.dumps(out["compare"]))
            assert same
    finally:
        shutil.rmtree(work, ignore_errors=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
