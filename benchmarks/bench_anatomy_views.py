"""Which views should place the entry and target: the two crops alone, or all four views?

    python benchmarks/bench_anatomy_views.py RUN --store S [--split val] [--frames 200] [--seed 0]

For a trained landmark run, the single-frame 3-D error (mm, median and mean) of the entry and
target, triangulated from the crops alone (``anatomy_from_crops = true``, the default) and from
every view that sees them, on the same frames of ``--split`` (val by default: the design choice
is made there, never on the test subjects or a real CT). Prints a Markdown table.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
from frames import open_run, parser

from xspine_model.policies import Observation
from xspine_model.policies.landmarks.config import ENTRY, TARGET


def main() -> None:
    args = parser(__doc__).parse_args()
    policy, eps, frames = open_run(args)
    rows = []
    for eid, t in frames:
        ep = eps.open(eid)
        sel = [ep.views.index(v) for v in policy.views]
        side, level = int(ep.actions[0, 10]), str(ep.attrs["level"])
        obs = Observation(t, ep.images_at(t)[sel], ep.projections[sel], tuple(policy.views), side, level)
        points = ep.landmark_points(t, policy.cfg.shaft_mm)
        for crops in (True, False):
            policy.cfg = dataclasses.replace(policy.cfg, anatomy_from_crops=crops)
            located = policy.locate(obs)
            for k, name in ((ENTRY, "entry"), (TARGET, "target")):
                tri = located[k].tri
                err = float(np.linalg.norm(tri.point - points[k])) if tri is not None else np.nan
                rows.append({"views": "crops" if crops else "all", "landmark": name, "error_mm": err})
    df = pd.DataFrame(rows)
    g = df.groupby(["landmark", "views"])["error_mm"].agg(["median", "mean", "count"])
    print(f"{args.split}: {len(df) // 4} frames of {len(eps)} episodes")
    print("| landmark | views | median mm | mean mm | placed |")
    print("|---|---|---|---|---|")
    for (mark, views), r in g.iterrows():
        print(f"| {mark} | {views} | {r['median']:.2f} | {r['mean']:.2f} | {int(r['count'])} |")


if __name__ == "__main__":
    main()
