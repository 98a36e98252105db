"""The study's ablations, trained: ACT with all four views, AP only, LAT only and without crops,
rolled out from random and from centre starts on the same test cases, the study's figures beside.

Each variant is the base config (``--config``, default ``pipelines/act.toml`` with
``--backbone`` as its landmark run) with its ``[model] views`` replaced; everything else (data,
schedule, seed, backbone) is the same, except that a variant whose views all look along one
direction (AP only, LAT only) cannot triangulate and so has no geometry token (the table's
``geometry`` column says which did). A view-ablated ACT runs the four-view
backbone on its own views only (``policies.act.backbone``). Trained on the store's train split, graded on its test
split (``--repeats`` seeded cases per trajectory, the same for every variant and reference):

| variant | views | the study (random start / centre start) |
|---|---|---|
| all | ap, lat, ap-crop, lat-crop | 68.5 / 41.0 % |
| ap-only | ap, ap-crop | 17.6 % |
| lat-only | lat, lat-crop | 0 % (never inserts) |
| no-crops | ap, lat | 42.2 % |

Resumable like ``bench_learning.py``: every run folder and eval table lives under OUT, a
finished one is reused, a killed training resumes from its last epoch and a killed eval from
its last rollout; the table (OUT/ablations.parquet, OUT/ablations.md) and the figure are
rewritten after every point, keeping the rows of earlier calls (so ``--inits center
--variants all`` adds a row to a table of random starts).

    XSPINE_THREADS=2 python benchmarks/bench_ablations.py --store STORE --backbone runs/landmarks \\
        --out bench-ablations --figure docs/ablations.png

``--split val`` grades on the val split instead (to choose on; the test split is graded once,
at the end), ``--references ''`` skips the reference policies, ``--inits random`` the centre
starts.

STORE: a cohort built with ``pipelines/cohort-constant.toml`` (the constant-speed labels the
geometry recipe is made for), its landmark run trained on the same train split.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import pandas as pd
from bench_learning import grade, trained  # the same grading and resumable training as the learning curves

from xspine_data.threads import cap_threads
from xspine_model.config import load_config

REPO = Path(__file__).resolve().parents[1]
VARIANTS = {
    "all": ("ap", "lat", "ap-crop", "lat-crop"),
    "ap-only": ("ap", "ap-crop"),
    "lat-only": ("lat", "lat-crop"),
    "no-crops": ("ap", "lat"),
}
STUDY = {("all", "random"): 68.5, ("all", "center"): 41.0, ("ap-only", "random"): 17.6,
         ("lat-only", "random"): 0.0, ("no-crops", "random"): 42.2}  # fmt: skip
REFERENCES = ("expert", "noisy-expert:2", "noisy-expert:4")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default=str(REPO / "pipelines" / "act.toml"))
    ap.add_argument("--backbone", default=None, help="the landmark run (replaces the config's [model] backbone)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, of " + ", ".join(VARIANTS))
    ap.add_argument("--repeats", type=int, default=3, help="test cases per trajectory")
    ap.add_argument("--split", default="test", help="the split graded (val: to choose on; test: once, at the end)")
    ap.add_argument("--references", default=",".join(REFERENCES), help="comma-separated reference policies ('' none)")
    ap.add_argument("--inits", default="random,center", help="comma-separated starts")
    ap.add_argument("--figure", default=None, help="PNG (default OUT/ablations.png)")
    a = ap.parse_args()
    cap_threads()
    out = Path(a.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    figure = Path(a.figure) if a.figure else out / "ablations.png"
    base = load_config(a.config)
    if a.backbone is not None:
        base = dataclasses.replace(base, model=dataclasses.replace(base.model, backbone=a.backbone))
    table: dict[tuple, dict] = {}  # (variant, init) -> row; an earlier call's rows are kept
    if (out / "ablations.parquet").exists():
        table = {(r["variant"], r["init"]): r for r in pd.read_parquet(out / "ablations.parquet").to_dict("records")}

    def record(row: dict) -> None:
        table[(row["variant"], row["init"])] = row
        df = pd.DataFrame(list(table.values()))
        df.to_parquet(out / "ablations.parquet", index=False)
        (out / "ablations.md").write_text(markdown(df) + "\n")
        plot(df, figure, a.split)
        print(json.dumps({k: row[k] for k in ("variant", "init", "acceptable_pct", "rollouts")}), flush=True)

    inits = [i for i in a.inits.split(",") if i]
    for ref in [r for r in a.references.split(",") if r]:
        for init in inits:
            figures = grade(a.store, out, f"{ref}-{init}", a.repeats, policy=ref, init=init, split=a.split)
            record({"variant": ref, "views": "", "geometry": "", "init": init, "study_pct": float("nan"), **figures})
    for name in a.variants.split(","):
        if name not in VARIANTS:
            raise SystemExit(f"expected variants among {list(VARIANTS)}, got {name!r}")
        cfg = dataclasses.replace(
            base, name=f"{base.name}-{name}", model=dataclasses.replace(base.model, views=VARIANTS[name])
        )
        run = out / "runs" / name
        t0 = time.perf_counter()
        seconds = trained(a.store, run, cfg)
        print(f"{name}: trained ({time.perf_counter() - t0:.0f} s this time, {seconds:.0f} s in all)", flush=True)
        for init in inits:
            figures = grade(a.store, out, f"{name}-{init}", a.repeats, run=str(run), init=init, split=a.split)
            study = STUDY.get((name, init), float("nan"))
            geometry = "yes" if cfg.model.geometry else "no"
            row = {"variant": name, "views": ",".join(VARIANTS[name]), "geometry": geometry, "init": init,
                   "study_pct": study}  # fmt: skip
            record({**row, "train_seconds": seconds, **figures})


def markdown(df: pd.DataFrame) -> str:
    cols = ["variant", "views", "geometry", "init", "rollouts", "acceptable_pct", "study_pct", "complete_pct",
            "entry_mm", "angle_deg", "not_inserted_pct"]  # fmt: skip
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in df.itertuples():
        cells = [getattr(r, c) for c in cols]
        lines.append("| " + " | ".join(f"{c:.1f}" if isinstance(c, float) else str(c) for c in cells) + " |")
    return "\n".join(lines)


def plot(df: pd.DataFrame, path: Path, split: str = "test") -> None:
    """Acceptable % per variant and start, ours beside the study's, the references as lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ours = df[df["variant"].isin(VARIANTS)]
    names = [v for v in VARIANTS if v in set(ours["variant"])]
    fig, ax = plt.subplots(figsize=(8, 3.8), dpi=100)
    x = np.arange(len(names))
    for k, (init, colour) in enumerate((("random", "C0"), ("center", "C1"))):
        got = [ours[(ours["variant"] == n) & (ours["init"] == init)]["acceptable_pct"].max() for n in names]
        study = [STUDY.get((n, init), np.nan) for n in names]
        ax.bar(x + (k - 0.5) * 0.38, got, 0.36, color=colour, label=f"xspine, {init} start")
        ax.scatter(x + (k - 0.5) * 0.38, study, marker="_", s=400, color="k", zorder=3,
                   label="the study" if k == 0 else None)  # fmt: skip
    for (_, r), style in zip(df[(df["variant"] == "noisy-expert:2") & (df["init"] == "random")].iterrows(), ("--",)):
        ax.axhline(r["acceptable_pct"], color="grey", ls=style, lw=1, label="noisy-expert:2, random start")
    ax.set_xticks(x, names)
    ax.set_ylim(0, 102)
    ax.set_ylabel(f"acceptable on {split} subjects, %")
    n = int(ours["rollouts"].max()) if len(ours) else 0
    ax.set_title(f"View and start ablations of ACT (n = {n} rollouts per bar)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
