"""What the open-loop benchmarks of a trained policy share: their command line (a run, a store,
a split, seeded frames) and the policy and episodes it names."""

from __future__ import annotations

import argparse

from xspine_data.dataset import Episodes
from xspine_data.threads import cap_threads


def parser(doc: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--store", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    return ap


def open_run(args):
    """(policy, episodes of the split, [(episode id, step)] seeded frames), threads capped."""
    cap_threads()
    from xspine_model.evaluation.diagnose import _frames
    from xspine_model.evaluation.evaluate import make_policy

    eps = Episodes(args.store, split=args.split)
    return make_policy(None, args.run), eps, _frames(eps, args.frames, args.seed)
