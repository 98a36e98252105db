"""``xspine-model report``: the study's tables and figures from evaluation tables.

Every number is a pandas group-by a user can repeat on the Parquet files
(``summary``, ``grades_by_level``); the figures are PNGs beside a Markdown
report:

- ``grades.png``: grade distribution per evaluation (grouped bars);
- ``levels-<name>.png``: grades per vertebral level (stacked bars);
- ``entry_angle.png``: entry distance and angular offset by level and by
  side (box plots; inserted rollouts only, as the study excludes the others).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from xspine_data.anatomy.levels import PROCEDURE_LEVELS

GRADES = list("ABCDE")


def load(paths: list[str]) -> pd.DataFrame:
    """Evaluation tables, concatenated, with ``eval`` naming each: its file stem, or
    ``folder/stem`` where two files share a stem (run-a/test.parquet, run-b/test.parquet)."""
    stems = [Path(p).stem for p in paths]
    names = [f"{Path(p).parent.name}/{Path(p).stem}" if stems.count(Path(p).stem) > 1 else Path(p).stem for p in paths]
    if len(set(names)) < len(names):
        names = [str(Path(p).with_suffix("")) for p in paths]
    frames = []
    for p, name in zip(paths, names):
        df = pd.read_parquet(p)
        df["eval"] = name
        frames.append(df)
    out = pd.concat(frames, ignore_index=True)
    for c in ("grade", "level", "side", "eval"):
        out[c] = out[c].astype(str)
    return out


def summary(df: pd.DataFrame) -> pd.DataFrame:
    """The study's ablation table: per evaluation, n, acceptable %, grade %, entry and angle
    (mean, sd; inserted only)."""
    g = df.groupby("eval", sort=False)
    grades = g.grade.value_counts(normalize=True).unstack(fill_value=0.0).reindex(columns=GRADES, fill_value=0.0) * 100
    ins = df[df.inserted].groupby("eval", sort=False)
    out = pd.DataFrame(
        {
            "n": g.size(),
            "acceptable %": g.acceptable.mean() * 100,
            "entry mm": ins.entry_mm.mean(),
            "entry sd": ins.entry_mm.std(),
            "angle deg": ins.angle_deg.mean(),
            "angle sd": ins.angle_deg.std(),
            "not inserted %": (1 - g.inserted.mean()) * 100,
        }
    )
    return out.join(grades.add_prefix("% ")).reindex(pd.unique(df["eval"]))  # the tables in the order given


def grades_by_level(df: pd.DataFrame) -> pd.DataFrame:
    """Grade shares (%) per vertebral level (cranial to caudal) for one evaluation."""
    t = (
        df.groupby("level")
        .grade.value_counts(normalize=True)
        .unstack(fill_value=0.0)
        .reindex(columns=GRADES, fill_value=0.0)
        * 100
    )
    return t.reindex([lv for lv in PROCEDURE_LEVELS if lv in t.index])


def markdown(df: pd.DataFrame, digits: int = 2) -> str:
    """A pipe table (pandas' ``to_markdown`` needs the optional tabulate package)."""

    def cell(v) -> str:
        return f"{v:.{digits}f}" if isinstance(v, float) else str(v)

    head = [str(df.index.name or "")] + [str(c) for c in df.columns]
    rows = [[cell(i)] + [cell(v) for v in r] for i, r in zip(df.index, df.itertuples(index=False))]
    return "\n".join(
        ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]
    )


def write_report(paths: list[str], out_dir: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    df = load(paths)
    summ = summary(df)
    colours = {"A": "#2ca02c", "B": "#98df8a", "C": "#ffbb78", "D": "#ff7f0e", "E": "#d62728"}
    fig, ax = plt.subplots(figsize=(1.2 + 1.4 * len(summ), 3.2), dpi=110)
    summ[[f"% {g}" for g in GRADES]].rename(columns=lambda c: c[2:]).plot.bar(
        ax=ax, color=[colours[g] for g in GRADES], rot=0
    )
    ax.set_ylabel("% of rollouts")
    ax.set_title("Gertzbein-Robbins grades")
    fig.tight_layout()
    fig.savefig(out / "grades.png")
    plt.close(fig)
    lines = [
        "# Evaluation report",
        "",
        f"Tables: {', '.join(paths)}",
        "",
        "## Summary (the study's ablation table form)",
        "",
        markdown(summ),
        "",
        "![grades](grades.png)",
        "",
    ]
    for name, part in df.groupby("eval", sort=False):
        lv = grades_by_level(part)
        fig, ax = plt.subplots(figsize=(max(4, 0.5 * len(lv) + 1.5), 3.2), dpi=110)
        lv.plot.bar(stacked=True, ax=ax, color=[colours[g] for g in GRADES], rot=0, width=0.8)
        ax.set_ylabel("% of rollouts")
        ax.set_title(f"{name}: grades per level")
        ax.legend(ncol=5, fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"levels-{name}.png")
        plt.close(fig)
        lines += [f"## {name}: grades per level (%)", "", markdown(lv, 1), "", f"![levels](levels-{name}.png)", ""]
    ins = df[df.inserted]
    if len(ins):
        fig, axs = plt.subplots(2, 2, figsize=(10, 6), dpi=110)
        for j, col in enumerate(("entry_mm", "angle_deg")):
            for i, by in enumerate(("level", "side")):
                ax = axs[i, j]
                keys = [k for k in (PROCEDURE_LEVELS if by == "level" else ("left", "right")) if k in set(ins[by])]
                evals = list(dict.fromkeys(ins["eval"]))
                data = [
                    ins.loc[(ins[by] == k) & (ins["eval"] == e), col].dropna().to_numpy() for k in keys for e in evals
                ]
                labels = [k if len(evals) == 1 else f"{k}\n{e}" for k in keys for e in evals]
                ax.boxplot(data, tick_labels=labels)
                ax.tick_params(axis="x", labelsize=6 if len(evals) > 1 else 9)
                ax.set_title(f"{col} by {by}")
        fig.tight_layout()
        fig.savefig(out / "entry_angle.png")
        plt.close(fig)
        lines += [
            "## Entry distance and angular offset (inserted rollouts)",
            "",
            "![entry and angle](entry_angle.png)",
            "",
        ]
    lines += [
        "## Repeat these numbers",
        "",
        "```python",
        "import pandas as pd",
        "from xspine_model.report import load, summary, grades_by_level",
        f"df = load({paths!r})",
        "summary(df)                                   # this report's summary table",
        "grades_by_level(df[df['eval'] == df['eval'].iloc[0]])",
        "```",
        "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
