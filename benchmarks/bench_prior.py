"""The landmark policy's level prior, open loop: pixel error of the entry and target per view on
seeded random frames of a split, for each widening of the prior (0: off).

    python benchmarks/bench_prior.py runs/lm-short-v2-prior --store xspine-store-cohort2 --split val

Choose ``prior_widen`` on val; the real CT's store (``--split train`` there) is a measurement only.
The run needs a prior in its statistics (trained with it, or ``xspine-model restat RUN``)."""

from __future__ import annotations

import dataclasses

import pandas as pd
from frames import detector_errors, open_run, parser


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--widen", default="0,1.5,2,3,4,6")
    ap.add_argument("--out", default=None, help="Parquet of the per-frame errors.")
    args = ap.parse_args()
    policy, eps, frames = open_run(args)
    if not policy.stats.prior:
        raise SystemExit(f"{args.run}: no level prior in its statistics; run `xspine-model restat {args.run}` first")
    widen = [float(w) for w in args.widen.split(",")]
    base = policy.cfg
    rows = []
    for eid, t in frames:
        ep = eps.open(eid)
        sel = [ep.views.index(v) for v in policy.views]
        side = int(ep.actions[0, 10])
        images = ep.images_at(t)[sel]
        errs = {}
        for w in widen:
            policy.cfg, policy._prior = dataclasses.replace(base, prior_widen=w), {}
            errs[w] = detector_errors(policy, ep, t, policy.detect(images, side, str(ep.attrs["level"]))[0])
        for i, (landmark, view, _) in enumerate(errs[widen[0]]):
            err = {f"widen {w:g}": errs[w][i][2] for w in widen}
            rows.append({"level": str(ep.attrs["level"]), "landmark": landmark, "view": view, **err})
    df = pd.DataFrame(rows)
    cols = [c for c in df.columns if c.startswith("widen")]
    pd.set_option("display.width", 200)
    print(f"{args.run} on {args.store} {args.split}: {args.frames} frames, seed {args.seed}; pixel error, mean")
    print(df.groupby(["landmark", "view"])[cols].mean().round(2).to_string())
    print("all, mean  ", df[cols].mean().round(2).to_dict())
    print("all, median", df[cols].median().round(2).to_dict())
    if args.out:
        df.to_parquet(args.out, index=False)


if __name__ == "__main__":
    main()
