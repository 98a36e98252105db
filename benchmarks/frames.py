"""What the open-loop benchmarks of a trained policy share: their command line (a run, a store,
a split, seeded frames) and the policy and episodes it names."""

from __future__ import annotations

import argparse

import numpy as np

from xspine_data.dataset import LANDMARKS, Episodes
from xspine_data.threads import cap_threads


def parser(doc: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--store", required=True)
    ap.add_argument("--split", default="val", help="train | val | test | all")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    return ap


def open_run(args):
    """(policy, episodes of the split, [(episode id, step)] seeded frames), threads capped."""
    cap_threads()
    from xspine_model.evaluation.diagnose import _frames
    from xspine_model.evaluation.evaluate import make_policy

    eps = Episodes(args.store, split=None if args.split == "all" else args.split)
    return make_policy(None, args.run), eps, _frames(eps, args.frames, args.seed)


def detector_errors(policy, ep, t: int, found: np.ndarray) -> list[tuple[str, str, float]]:
    """(landmark, view, pixel error) of the entry and target in each of the policy's views where
    the landmark is visible at step t; ``found``: the detector's (V, K, 2) on the policy's views."""
    sel = [ep.views.index(v) for v in policy.views]
    truth, visible = ep.landmarks(t, policy.cfg.shaft_mm)
    return [
        (LANDMARKS[k], view, float(np.linalg.norm(found[v, k] - truth[sel[v], k])))
        for k in (2, 3)
        for v, view in enumerate(policy.views)
        if visible[sel[v], k]
    ]
