"""Learning curves: acceptable % on held-out test subjects against training samples, training
episodes and DAgger rounds, per policy, with the noisy-expert:2 and :4 references on the same cases.

Each point is a policy trained on the store's train split and rolled out on its test split
(``--repeats`` cases per trajectory, seeded by (seed 0, trajectory, repeat): every point and
every reference is graded on the same cases):

- **samples**: the config as it is, with as many epochs as ``--samples`` N needs
  (N = epochs x samples_per_epoch), each a whole training with its own schedule; ``--full
  KIND=RUN`` adds a run already trained with the config (its own samples);
- **episodes**: the train split's subjects cut to each share of ``--subjects`` (nested
  subsets, ``[train] subjects``), each trained on ``--subjects-samples`` samples; the whole
  split is the samples point of that size;
- **DAgger rounds**: each round of a ``xspine-model dagger`` run (``--dagger KIND=RUN``).

Resumable across runs, not bounded in one: every point is a run folder and an eval table
under OUT; a finished one is reused, a killed training resumes from its last epoch and a killed
eval from its last rollout. The table (OUT/learning.parquet) and the figure are rewritten after
every point, from the points finished so far.

    XSPINE_THREADS=2 python benchmarks/bench_learning.py --store cohort-store --out bench-learning \\
        --policy landmarks=pipelines/landmarks.toml --samples 4096,16384 --full landmarks=runs/landmarks \\
        --subjects 0.25,0.5 --subjects-samples 16384 --dagger landmarks=runs/dagger-landmarks \\
        --figure docs/learning-curve.png
    python benchmarks/bench_learning.py --replot bench-learning/learning.parquet docs/learning-curve.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import pandas as pd

from xspine_data.dataset import Episodes
from xspine_data.threads import cap_threads
from xspine_model.config import load_config
from xspine_model.datasets.windows import subject_share
from xspine_model.evaluation.evaluate import evaluate
from xspine_model.training.train import train

REFERENCES = ("noisy-expert:2", "noisy-expert:4")


def pairs(values: list[str]) -> dict[str, str]:
    out = {}
    for v in values or []:
        kind, _, path = v.partition("=")
        if not path:
            raise SystemExit(f"expected KIND=PATH, got {v!r}")
        out[kind] = path
    return out


def grade(
    store: str,
    out: Path,
    name: str,
    repeats: int,
    run: str | None = None,
    policy: str | None = None,
    init: str | None = None,
    split: str = "test",
) -> dict:
    """Test-split (or ``split``) figures of a run (or a reference policy) from the store's starts
    (or ``init``), its table kept as OUT/eval/NAME.parquet."""
    path = out / "eval" / f"{name.replace(':', '-')}.parquet"
    params = {"split": split, "repeats": repeats, "seed": 0, **({"init": init} if init else {})}
    rows = evaluate(store, policy, split=split, init=init, run=run, repeats=repeats, out=str(path), resume=True,
                    params=params)  # fmt: skip
    df = pd.DataFrame(rows)
    entered = df[df["inserted"]]
    return {
        "rollouts": len(df),
        "acceptable_pct": 100.0 * df["acceptable"].mean(),
        "complete_pct": 100.0 * df["complete"].mean(),
        "entry_mm": float(entered["entry_mm"].mean()) if len(entered) else math.nan,
        "angle_deg": float(entered["angle_deg"].mean()) if len(entered) else math.nan,
        "not_inserted_pct": 100.0 * (1.0 - df["inserted"].mean()),
    }


def trained(store: str, run: Path, cfg) -> float:
    """Train ``cfg`` into ``run`` unless done (a killed run resumes); its training seconds."""
    if not (run / "summary.json").exists():
        train(store, str(run), cfg, resume=True, progress=False)
    return float(pd.read_csv(run / "log.csv")["seconds"].sum())


def run_config(cfg, samples: int, subjects: float = 1.0):
    epochs = max(1, math.ceil(samples / cfg.train.samples_per_epoch))
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=epochs, subjects=subjects))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--policy", action="append", required=True, help="KIND=CONFIG (repeatable)")
    ap.add_argument("--samples", default="", help="comma-separated training sample counts")
    ap.add_argument("--full", action="append", help="KIND=RUN trained with the config as it is")
    ap.add_argument("--subjects", default="", help="comma-separated shares of the train subjects")
    ap.add_argument("--subjects-samples", type=int, default=16384, help="training samples of the episodes points")
    ap.add_argument("--subjects-for", default="", help="comma-separated kinds that get episodes points (default all)")
    ap.add_argument("--dagger", action="append", help="KIND=RUN of xspine-model dagger")
    ap.add_argument("--repeats", type=int, default=1, help="test cases per trajectory")
    ap.add_argument("--figure", default=None, help="PNG (default OUT/learning-curve.png)")
    a = ap.parse_args()
    cap_threads()
    out = Path(a.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    figure = Path(a.figure) if a.figure else out / "learning-curve.png"
    configs = {k: load_config(v) for k, v in pairs(a.policy).items()}
    full, dagger = pairs(a.full), pairs(a.dagger)
    samples = [int(s) for s in a.samples.split(",") if s]
    shares = [float(s) for s in a.subjects.split(",") if s]
    train_eps = Episodes(a.store, split="train")
    table: list[dict] = []

    def record(row: dict) -> None:
        table.append(row)
        df = pd.DataFrame(table)
        df.to_parquet(out / "learning.parquet", index=False)
        plot(df, figure)
        print(json.dumps({k: row[k] for k in ("policy", "axis", "x", "acceptable_pct", "rollouts")}), flush=True)

    for ref in REFERENCES:
        record({"policy": ref, "axis": "reference", "x": math.nan, **grade(a.store, out, ref, a.repeats, policy=ref)})
    for kind, cfg in configs.items():
        base = {"policy": kind, "samples": 0, "episodes": len(train_eps), "subjects": 1.0, "round": -1}
        if kind in dagger:
            rounds = pd.read_parquet(Path(dagger[kind]) / "rounds.parquet")
            for r in rounds.itertuples():
                folder = Path(dagger[kind]) / f"round-{r.round}"
                figures = grade(a.store, out, f"{kind}-dagger-{r.round}", a.repeats, run=str(folder))
                row = {**base, "axis": "dagger", "x": r.round, "round": r.round, "run": str(folder)}
                record({**row, "samples": int(r.samples), "train_seconds": float(r.train_seconds), **figures})
        episodes_points = not a.subjects_for or kind in a.subjects_for.split(",")
        points = [(n, 1.0) for n in samples]
        points += [(a.subjects_samples, f) for f in shares if f < 1.0 and episodes_points]
        for n, share in points:
            rcfg = run_config(cfg, n, share)
            name = f"{kind}-samples-{n}" + (f"-subjects-{share:g}" if share < 1.0 else "")
            t0 = time.perf_counter()
            seconds = trained(a.store, out / "runs" / name, rcfg)
            print(f"{name}: trained ({time.perf_counter() - t0:.0f} s this time)", flush=True)
            figures = grade(a.store, out, name, a.repeats, run=str(out / "runs" / name))
            ids = subject_share(train_eps, share, cfg.train.seed)
            n_samples = rcfg.train.epochs * rcfg.train.samples_per_epoch
            row = {**base, "samples": n_samples, "episodes": len(ids), "subjects": share, "run": name}
            axis = "episodes" if share < 1.0 else "samples"
            record({**row, "axis": axis, "x": n_samples if axis == "samples" else len(ids), "train_seconds": seconds,
                    **figures})  # fmt: skip
            if (
                share == 1.0 and n == a.subjects_samples and shares and episodes_points
            ):  # the whole split: also an episodes point
                record({**row, "axis": "episodes", "x": len(ids), "train_seconds": seconds, **figures})
        if kind in full:
            run = Path(full[kind])
            recorded = json.loads((run / "config.json").read_text())["train"]
            epochs = len(pd.read_csv(run / "log.csv"))  # those trained: a run may stop before its schedule ends
            n_samples = epochs * int(recorded["samples_per_epoch"])
            figures = grade(a.store, out, f"{kind}-full", a.repeats, run=str(run))
            seconds = float(pd.read_csv(run / "log.csv")["seconds"].sum())
            row = {**base, "axis": "samples", "x": n_samples, "samples": n_samples, "run": str(run)}
            record({**row, "train_seconds": seconds, **figures})


def plot(df: pd.DataFrame, path: Path) -> None:
    """Three panels (samples, episodes, DAgger rounds): acceptable % per policy, references dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), dpi=100, sharey=True)
    refs = df[df["axis"] == "reference"]
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    kinds = sorted(df.loc[df["axis"] != "reference", "policy"].unique())
    colours = {k: cycle[i % len(cycle)] for i, k in enumerate(kinds)}  # one colour per policy in every panel
    n = int(df["rollouts"].max()) if len(df) else 0
    for ax, axis, label in zip(
        axes,
        ("samples", "episodes", "dagger"),
        ("training samples (log scale)", "training episodes (nested subsets of subjects)", "DAgger round"),
    ):
        part = df[df["axis"] == axis]
        for kind, g in part.groupby("policy", sort=True):
            g = g.sort_values("x")
            ax.plot(
                g["x"],
                g["acceptable_pct"],
                "o-",
                color=colours[kind],
                label=f"{kind} (n = {int(g['rollouts'].max())} per point)",
            )
        for (_, r), style in zip(refs.iterrows(), ("--", ":")):
            ax.axhline(r["acceptable_pct"], color="grey", ls=style, lw=1, label=f"{r['policy']}")
        if axis == "samples" and len(part):
            ax.set_xscale("log")
            ticks = sorted(part["x"].unique())
            ax.set_xticks(ticks, [f"{t / 1000:.0f}k" for t in ticks])
            ax.minorticks_off()
        if axis == "dagger":
            ax.set_xticks(sorted(part["x"].unique()) if len(part) else [0, 1, 2, 3])
        ax.set_xlabel(label)
        ax.set_ylim(-2, 102)
        ax.grid(True, alpha=0.3)
        budget = sorted(part["samples"].unique()) if axis == "episodes" and len(part) else []
        titles = {
            "samples": "Samples (all train episodes)",
            "episodes": "Episodes" + (f" ({budget[0] / 1000:.0f}k samples each)" if len(budget) == 1 else ""),
            "dagger": "Corrections (DAgger)",
        }
        ax.set_title(titles[axis])
    axes[0].set_ylabel("acceptable on test subjects, %")
    handles, labels = axes[0].get_legend_handles_labels()
    for ax in axes[1:]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(f"Learning curves: grade A or B on the held-out test subjects (n = {n} rollouts per point)")
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path)
    plt.close(fig)


def replot(table: str, figure: str) -> None:
    """Redraw the figure from a finished or partial table (``python bench_learning.py --replot T F``)."""
    plot(pd.read_parquet(table), Path(figure))


if __name__ == "__main__":
    import sys

    if sys.argv[1:2] == ["--replot"]:
        replot(sys.argv[2], sys.argv[3])
    else:
        main()
