"""``xspine-model report``: the study's tables and figures from evaluation tables.

Every number is a pandas group-by a user can repeat on the Parquet files
(``summary``, ``grades_by_level``, ``figures_by_level``); the figures are PNGs beside a Markdown
report:

- ``grades.png``: grade distribution per evaluation (grouped bars; n and
  the complete share per evaluation under its name);
- ``levels-<name>.png``: grades per vertebral level (stacked bars; n over
  each bar; the table has an ``n`` column);
- ``entry_angle.png``: entry distance and angular offset by level and by
  side (box plots, one colour per evaluation, n over each box; inserted
  rollouts only, as the study excludes the others).

Legends sit outside the axes (right of them), so they cover no bar or box;
crowded tick labels are slanted.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from xspine_data.anatomy.levels import SPINE_LEVELS
from xspine_data.errors import InputError

from .grading import COMPLETE_MM

GRADES = list("ABCDE")


#: what the report reads of an evaluation table (docs/tables.md, "Evaluation table")
NEEDED = ("grade", "level", "side", "acceptable", "inserted", "entry_mm", "angle_deg")


def read_eval(path: str) -> pd.DataFrame:
    """One evaluation table, or an ``InputError`` naming the file: unreadable as Parquet
    (truncated, corrupt, not Parquet), or lacking the columns the report reads (another table)."""
    try:
        df = pd.read_parquet(path)
    except Exception as e:  # pyarrow raises several types for a damaged file; each is one line here
        cause = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"Expected an evaluation table (Parquet). Got an unreadable file instead ({cause})",
                         file=str(path)) from None  # fmt: skip
    missing = [c for c in NEEDED if c not in df.columns]
    if missing:
        raise InputError(
            f"Expected an evaluation table from xspine-model eval. Got a table without {', '.join(missing)} instead",
            file=str(path),
        )
    return df


def load(paths: list[str]) -> pd.DataFrame:
    """Evaluation tables, concatenated, with ``eval`` naming each: its file stem, or
    ``folder/stem`` where two files share a stem (run-a/test.parquet, run-b/test.parquet)."""
    stems = [Path(p).stem for p in paths]
    names = [f"{Path(p).parent.name}/{Path(p).stem}" if stems.count(Path(p).stem) > 1 else Path(p).stem for p in paths]
    if len(set(names)) < len(names):
        names = [str(Path(p).with_suffix("")) for p in paths]
    frames = []
    for p, name in zip(paths, names):
        df = read_eval(p)
        df["eval"] = name
        frames.append(df)
    out = pd.concat(frames, ignore_index=True)
    for c in ("grade", "level", "side", "eval"):
        out[c] = out[c].astype(str)
    return out


def _with_figure_columns(df: pd.DataFrame) -> pd.DataFrame:
    """``df`` with the columns the figures read: complete as a float, NaN columns for tables written
    before they existed, and each rollout's overshoot and whether it ran to its budget."""
    df = df.assign(complete=df["complete"].astype(float) if "complete" in df else float("nan"))
    for c in ("target_mm", "depth_error_mm", "steps", "max_steps", "post_insertion_updates", "shots", "dap_gycm2",
              "kar_mgy"):  # fmt: skip
        if c not in df:
            df = df.assign(**{c: float("nan")})
    return df.assign(
        overshoot=(df.inserted & (df.depth_error_mm > COMPLETE_MM)).astype(float).where(df.depth_error_mm.notna()),
        budget=(df.steps >= df.max_steps).astype(float).where(df.max_steps.notna()),
    )


def summary(df: pd.DataFrame) -> pd.DataFrame:
    """The study's ablation table: per evaluation, n, acceptable %, complete % (acceptable and at the
    planned depth; NaN for tables written before it was graded), grade %, entry and angle (mean, sd;
    inserted only), the tip's distance from the planned target (inserted only), overshoot % (an
    inserted tip more than ``COMPLETE_MM`` past the planned depth), the rollouts that ran to their
    step budget (the policy never said it was done), the mean post-insertion pose updates, and
    the imaging: shots a rollout (median), its dose-area product (mGy cm^2) and reference air kerma
    (mGy), means (NaN for tables written before they were counted)."""
    df = _with_figure_columns(df)
    g = df.groupby("eval", sort=False)
    grades = g.grade.value_counts(normalize=True).unstack(fill_value=0.0).reindex(columns=GRADES, fill_value=0.0) * 100
    return _figures(df, "eval").join(grades.add_prefix("% ")).reindex(pd.unique(df["eval"]))  # in the order given


def _figures(df: pd.DataFrame, by: str) -> pd.DataFrame:
    """``summary``'s figures (without the grade shares) per value of column ``by``."""
    g = df.groupby(by, sort=False, observed=True)
    ins = df[df.inserted].groupby(by, sort=False, observed=True)
    return pd.DataFrame(
        {
            "n": g.size(),
            "acceptable %": g.acceptable.mean() * 100,
            "complete %": g.complete.mean() * 100,
            "entry mm": ins.entry_mm.mean(),
            "entry sd": ins.entry_mm.std(),
            "angle deg": ins.angle_deg.mean(),
            "angle sd": ins.angle_deg.std(),
            "target mm": ins.target_mm.mean(),
            "not inserted %": (1 - g.inserted.mean()) * 100,
            "overshoot %": g.overshoot.mean() * 100,
            "to budget %": g.budget.mean() * 100,
            "post-insertion updates": g.post_insertion_updates.mean(),
            "shots": g.shots.median(),
            "DAP mGy cm2": g.dap_gycm2.mean() * 1e3,
            "K_a,r mGy": g.kar_mgy.mean(),
        }
    )


def grades_by_level(df: pd.DataFrame) -> pd.DataFrame:
    """Per vertebral level (cranial to caudal) for one evaluation: ``n`` rollouts and the grade
    shares (%) A-E."""
    g = df.groupby("level")
    t = g.grade.value_counts(normalize=True).unstack(fill_value=0.0).reindex(columns=GRADES, fill_value=0.0) * 100
    t.insert(0, "n", g.size())
    return t.reindex([lv for lv in SPINE_LEVELS if lv in t.index])


def figures_by_level(df: pd.DataFrame) -> pd.DataFrame:
    """Per vertebral level (cranial to caudal) for one evaluation: ``n`` rollouts, acceptable %,
    complete %, the entry and angle means (inserted only), not inserted %, the median shots and the
    mean dose-area product: the working view of a real CT, whose misses gather at some levels."""
    t = _figures(_with_figure_columns(df), "level")
    t = t[["n", "acceptable %", "complete %", "entry mm", "angle deg", "not inserted %", "shots", "DAP mGy cm2"]]
    return t.reindex([lv for lv in SPINE_LEVELS if lv in t.index])


def markdown(df: pd.DataFrame, digits: int = 2) -> str:
    """A pipe table (pandas' ``to_markdown`` needs the optional tabulate package)."""

    def cell(v) -> str:
        return f"{v:.{digits}f}" if isinstance(v, float) else str(v)

    head = [str(df.index.name or "")] + [str(c) for c in df.columns]
    rows = [[cell(i)] + [cell(v) for v in r] for i, r in zip(df.index, df.itertuples(index=False))]
    return "\n".join(
        ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]
    )


GRADE_COLOURS = {"A": "#2ca02c", "B": "#98df8a", "C": "#ffbb78", "D": "#ff7f0e", "E": "#d62728"}
EVAL_COLOURS = ("#1f77b4", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf", "#393b79")
BOX_METRICS = {"entry_mm": "entry distance (mm)", "angle_deg": "angular offset (deg)"}


def _legend_outside(ax, **kw):
    """A legend right of ``ax``, outside it (so it covers no bar)."""
    return ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, fontsize=8, **kw)


def _spread_tick_labels(fig, ax) -> None:
    """Slant the x tick labels of ``ax`` if any two overlap (after a draw)."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(r) for t in ax.get_xticklabels() if t.get_text()]
    if any(a.x1 > b.x0 for a, b in zip(boxes, boxes[1:])):
        for t in ax.get_xticklabels():
            t.set_rotation(35)
            t.set_horizontalalignment("right")
            t.set_rotation_mode("anchor")
        fig.tight_layout()


def grades_figure(summ: pd.DataFrame):
    """Grade shares per evaluation (grouped bars; ``summary``'s rows), n in the tick labels."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2.4 + 1.4 * len(summ), 3.4), dpi=110)
    x = range(len(summ))
    w = 0.8 / len(GRADES)
    for j, g in enumerate(GRADES):
        ax.bar([i + (j - 2) * w for i in x], summ[f"% {g}"], w, color=GRADE_COLOURS[g], label=g)
    ticks = [
        f"{name}\nn={int(n)}" + (f"\ncomplete {c:.0f} %" if c == c else "")
        for name, n, c in zip(summ.index, summ["n"], summ["complete %"])
    ]
    ax.set_xticks(list(x), ticks, fontsize=8)
    ax.set_xlabel("evaluation (n rollouts)")
    ax.set_ylabel("% of rollouts")
    ax.set_ylim(0, 105)
    ax.set_title("Gertzbein-Robbins grades")
    _legend_outside(ax, title="grade")
    fig.tight_layout()
    _spread_tick_labels(fig, ax)
    return fig


def levels_figure(name: str, lv: pd.DataFrame):
    """Grade shares per level for one evaluation (stacked bars; ``grades_by_level``), n above each bar."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(4.0, 0.5 * len(lv) + 1.5) + 1.0, 3.4), dpi=110)
    x = list(range(len(lv)))
    bottom = [0.0] * len(lv)
    for g in GRADES:
        ax.bar(x, lv[g], 0.8, bottom=bottom, color=GRADE_COLOURS[g], label=g)
        bottom = [b + h for b, h in zip(bottom, lv[g])]
    for i, n in zip(x, lv["n"]):
        ax.text(i, 101.5, f"n={int(n)}", ha="center", va="bottom", fontsize=7, gid="bar-n")
    ax.set_xticks(x, list(lv.index))
    ax.set_xlim(-0.6, len(lv) - 0.4)
    ax.set_ylim(0, 112)
    ax.set_yticks(range(0, 101, 20))
    ax.set_xlabel("vertebral level")
    ax.set_ylabel("% of rollouts")
    ax.set_title(f"{name}: grades per level", pad=4)
    _legend_outside(ax, title="grade")
    fig.tight_layout()
    _spread_tick_labels(fig, ax)
    return fig


def entry_angle_figure(ins: pd.DataFrame):
    """Entry distance and angular offset of inserted rollouts (box plots) by level (top two
    rows) and by side (bottom row), one colour per evaluation, n printed over each box."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    evals = list(dict.fromkeys(ins["eval"]))
    levels = [k for k in SPINE_LEVELS if k in set(ins["level"])]
    sides = [k for k in ("left", "right") if k in set(ins["side"])]
    width = min(30.0, max(8.0, 3.0 + 0.3 * len(levels) * len(evals)))
    fig = plt.figure(figsize=(width, 10.5), dpi=100)
    grid = fig.add_gridspec(3, 2)
    panels = [
        (fig.add_subplot(grid[0, :]), "entry_mm", "level", levels),
        (fig.add_subplot(grid[1, :]), "angle_deg", "level", levels),
        (fig.add_subplot(grid[2, 0]), "entry_mm", "side", sides),
        (fig.add_subplot(grid[2, 1]), "angle_deg", "side", sides),
    ]
    for ax, col, by, keys in panels:
        _box_panel(ax, ins, col, by, keys, evals)
    handles = [Patch(facecolor=EVAL_COLOURS[j % len(EVAL_COLOURS)], label=e) for j, e in enumerate(evals)]
    handles += [
        Line2D([], [], color="black", lw=1.5, label="median"),
        Line2D([], [], ls="none", marker="o", ms=4, mfc="none", mec="black", label="beyond 1.5 IQR"),
    ]
    _legend_outside(panels[0][0], handles=handles, title="evaluation")
    fig.tight_layout()
    for ax, *_ in panels:
        _spread_tick_labels(fig, ax)
    return fig


def _box_panel(ax, ins: pd.DataFrame, col: str, by: str, keys: list[str], evals: list[str]) -> None:
    """Boxes of ``col`` per key of ``by`` (grouped, one per evaluation), n over each box."""
    from matplotlib.transforms import blended_transform_factory

    w = 0.8 / len(evals)
    top = blended_transform_factory(ax.transData, ax.transAxes)
    values = ins[col].dropna()
    hi = float(values.max()) if len(values) else 1.0
    for j, e in enumerate(evals):
        colour = EVAL_COLOURS[j % len(EVAL_COLOURS)]
        part = ins[ins["eval"] == e]
        pos, data = [], []
        for i, key in enumerate(keys):
            x = part.loc[part[by] == key, col].dropna().to_numpy()
            p = i + (j - (len(evals) - 1) / 2) * w
            ax.text(
                p,
                0.985,
                f"n={len(x)}",
                transform=top,
                rotation=90 if len(evals) > 1 else 0,
                ha="center",
                va="top",
                fontsize=7,
                gid="box-n",
            )
            if len(x):
                pos.append(p)
                data.append(x)
        if data:
            ax.boxplot(
                data,
                positions=pos,
                widths=0.8 * w,
                patch_artist=True,
                manage_ticks=False,
                boxprops={"facecolor": colour},
                medianprops={"color": "black", "lw": 1.5},
                flierprops={"marker": "o", "markersize": 3, "markerfacecolor": "none", "markeredgecolor": colour},
            )
    ax.set_xticks(range(len(keys)), keys, fontsize=9)
    ax.set_xlim(-0.5, len(keys) - 0.5)
    ax.set_ylim(min(0.0, float(values.min()) if len(values) else 0.0), hi * (1.45 if len(evals) > 1 else 1.2) + 0.1)
    ax.set_xlabel("vertebral level" if by == "level" else "side")
    ax.set_ylabel(BOX_METRICS[col])
    ax.set_title(f"{BOX_METRICS[col]} by {by}", fontsize=10)


def write_report(paths: list[str], out_dir: str) -> Path:
    """``report.md`` and its PNGs in ``out_dir`` from the evaluation tables ``paths``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    df = load(paths)
    summ = summary(df)
    fig = grades_figure(summ)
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
        fig = levels_figure(name, lv)
        fig.savefig(out / f"levels-{name}.png")
        plt.close(fig)
        lines += [
            f"## {name}: grades per level (n rollouts, %)",
            "",
            markdown(lv, 1),
            "",
            f"![levels](levels-{name}.png)",
            "",
            f"## {name}: figures per level (entry and angle: inserted rollouts)",
            "",
            markdown(figures_by_level(part), 1),
            "",
        ]
    ins = df[df.inserted]
    if len(ins):
        fig = entry_angle_figure(ins)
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
        "from xspine_model.evaluation.report import load, summary, grades_by_level",
        f"df = load({paths!r})",
        "summary(df)                                   # this report's summary table",
        "grades_by_level(df[df['eval'] == df['eval'].iloc[0]])",
        "```",
        "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
