"""How fast ACT's detector cache reads a stored episode at each detector batch size, and whether
every batch size gives the same arrays.

``policies.act.cache.encode`` runs a landmark run's frozen detector over an episode's frames,
``frames`` frames (of all the run's views) a batch. On seeded random episodes of one split, each
batch size in ``--frames`` encodes each episode ``--repeats`` times, the sizes interleaved so
that a machine's drift falls on all of them alike. Reported per batch size: the median seconds
an episode (the encoding alone; the episode's read is timed apart) and whether its arrays equal
the first size's bit for bit (a batch size that changes the convolutions' algorithm changes
the last bits, and then a cache built at one size would not train as one built at another).

    XSPINE_THREADS=2 python benchmarks/bench_cache.py --store STORE --landmarks runs/landmarks \\
        --split train --episodes 4 --out benchmarks/out/cache-STORE.json

2026-12-24, v7 cohort, `runs/lm-t2`, 4 train episodes x 3, 2 cores: 1.27 s an episode in batches of
32 frames, 0.97 in 16, 0.74 in 8 and in 4, all bit-equal (docs/results.md).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from bench_memory import _CacheStats, _views  # the same detector record and image scaling

from xspine_data.dataset import Episodes
from xspine_data.threads import cap_threads
from xspine_model.policies.act import cache
from xspine_model.policies.act.backbone import LandmarkBackbone, describe, load_weights
from xspine_model.policies.landmarks import Stats as LandmarkStats


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--landmarks", required=True, help="a trained landmark run (folder or checkpoint)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", default="32,16,8,4", help="batch sizes, comma-separated; the first is the reference")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    threads = cap_threads()
    sizes = [int(f) for f in args.frames.split(",")]
    info = describe(args.landmarks, tuple(_views(args.landmarks)))
    views = tuple(info["model"]["views"])
    detector = LandmarkBackbone(info, views, frozen=True)
    load_weights(detector, info)
    detector.eval()
    lm_stats = LandmarkStats.from_dict(info["stats"])
    stats = _CacheStats(info, lm_stats.image_mean, lm_stats.image_std)
    eps = Episodes(args.store, split=args.split)
    rng = np.random.default_rng(args.seed)
    ids = sorted(rng.choice(eps.ids, min(args.episodes, len(eps)), replace=False).tolist())
    seconds = {f: [] for f in sizes}
    same = dict.fromkeys(sizes, True)
    reads = []
    for eid in ids:
        t0 = time.perf_counter()
        ep = eps.open(eid)
        images = ep.images()[:, [ep.views.index(v) for v in views]]
        reads.append(time.perf_counter() - t0)
        side, level = int(ep.actions[0, 10]), str(ep.attrs["level"])
        ref = None
        for _ in range(args.repeats):
            for f in sizes:
                t0 = time.perf_counter()
                got = cache.encode(detector, images, side, stats, level, frames=f)
                seconds[f].append(time.perf_counter() - t0)
                if ref is None:  # the first size's arrays
                    ref = got
                same[f] &= all(np.array_equal(ref[k], got[k]) for k in ref)
    rows = [
        {"frames": f, "seconds_per_episode": float(np.median(seconds[f])), "bit_equal_to_first": bool(same[f])}
        for f in sizes
    ]
    out = {
        "store": args.store,
        "landmarks": args.landmarks,
        "split": args.split,
        "episodes": ids,
        "frames_per_episode": int(images.shape[0]),
        "views": list(views),
        "threads": threads,
        "repeats": args.repeats,
        "read_seconds_per_episode": float(np.median(reads)),
        "sizes": rows,
    }
    for r in rows:
        print(f"{r['frames']:>3} frames a batch: {r['seconds_per_episode']:.2f} s an episode, "
              f"bit-equal to {sizes[0]}: {r['bit_equal_to_first']}")  # fmt: skip
    print(f"episode read: {out['read_seconds_per_episode']:.3f} s")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
