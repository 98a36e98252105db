"""Episode synthesis on the real CT: seconds and bytes per episode (issue 5).

Runs the ``episodes`` stage's own unit (``stages.episodes.run``) on accepted
trajectories of the real example CT in a built plan store (the one
``bench_plan.py`` writes), with the default pipeline: 200 steps x 4 views x
256 x 256, rendering and writing included. The first episode of the
subject also pays for reading and laying out the CT (once per subject and
worker); the figures report it apart. Target (2 cores, one worker): <= 3 s
per episode. Episodes go to a scratch copy of the store, never the source.

    python benchmarks/bench_episodes.py [--store benchmarks/out/plan-store] [--levels T8,L1] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import time
from pathlib import Path

from xspine_data.config import load_pipeline
from xspine_data.stages import episodes as stage
from xspine_data.store import Store


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", default="benchmarks/out/plan-store")
    ap.add_argument("--scratch", default="benchmarks/out/episodes-store")
    ap.add_argument("--subject", default="cxr")
    ap.add_argument("--levels", default="T8,L1")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/out/episodes.json")
    ap.add_argument("--out-png", default="benchmarks/out/episode.png", help="picture of the first episode")
    args = ap.parse_args()
    src = Store(args.store)
    scratch = Path(args.scratch)
    shutil.rmtree(scratch, ignore_errors=True)
    (scratch / "manifests").mkdir(parents=True)
    for name in ("trajectories", "subjects", "vertebrae"):
        shutil.copy(Path(args.store) / "manifests" / f"{name}.parquet", scratch / "manifests")
    objects = scratch / "objects"
    objects.mkdir()
    for stage_dir in ("import", "plan"):
        (objects / stage_dir).symlink_to((Path(args.store) / "objects" / stage_dir).resolve())
    st = Store(scratch)
    params = load_pipeline().episode_stage
    rows = [
        r
        for r in src.read_table("trajectories").to_pylist()
        if r["subject"] == args.subject and r["level"] in args.levels.split(",")
    ]
    by_vertebra: dict = {}
    for r in rows:
        by_vertebra.setdefault(r["level"], {})[r["side"]] = {
            k: r[k] for k in ("key", "import_key", "reason", "direction")
        }
    times, sizes, keys = [], [], []
    for r in rows:
        if not r["accepted"]:
            continue
        payload = {
            k: r[k] for k in ("subject", "level", "side", "trajectory", "entry_mm", "target_mm", "direction", "dataset")
        }
        payload["sides"] = by_vertebra[r["level"]]
        for rep in range(args.repeats):
            inputs = {"trajectory": r["trajectory"], "plan": r["key"], "import": r["import_key"], "repeat": rep}
            key = stage.key_for(params, inputs)
            t = time.perf_counter()
            stage.run(payload, params, inputs, key, st)
            times.append(time.perf_counter() - t)
            keys.append((key, f"{r['trajectory']}/{rep}"))
            sizes.append(_size(Path(st.object_path("episodes", key))))
            print(f"{r['trajectory']}/{rep}: {times[-1]:.2f} s, {sizes[-1] / 2**20:.1f} MiB", flush=True)
    out = {
        "episodes": len(times),
        "steps": params.episodes.steps,
        "views": list(params.episodes.views),
        "image_px": params.sim.image_px,
        "first_episode_s (reads and lays out the CT)": times[0],
        "per_episode_s_after_first": sorted(times[1:])[len(times[1:]) // 2] if len(times) > 1 else None,
        "per_episode_s_max_after_first": max(times[1:]) if len(times) > 1 else None,
        "bytes_per_episode_median": sorted(sizes)[len(sizes) // 2],
        "raw_image_bytes_per_episode": params.episodes.steps * len(params.episodes.views) * params.sim.image_px**2 * 2,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }
    print(json.dumps(out, indent=1))
    Path(args.out).write_text(json.dumps(out, indent=1))
    if args.out_png:
        from xspine_data.dataset import Episode
        from xspine_data.show import draw_episode

        draw_episode(Episode(st, keys[0][0], keys[0][1]), args.out_png)


if __name__ == "__main__":
    main()
