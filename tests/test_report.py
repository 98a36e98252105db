"""xspine-model report: its tables against hand counts, the files it writes, and its figures
(legends clear of bars and boxes, n printed, labels apart); the training loss plot."""

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from xspine_model.evaluation.evaluate import EVAL_SCHEMA, write_table
from xspine_model.evaluation.report import (
    entry_angle_figure,
    figures_by_level,
    grades_by_level,
    grades_figure,
    levels_figure,
    load,
    summary,
    write_report,
)


def _rows(grades, levels, entries, inserted=None):
    inserted = inserted or [True] * len(grades)
    base = {f.name: None for f in EVAL_SCHEMA}
    out = []
    for i, (g, lv, e, ins) in enumerate(zip(grades, levels, entries, inserted)):
        out.append(
            {
                **base,
                "run": "r",
                "checkpoint_digest": "",
                "policy": "p",
                "split": "test",
                "subject": f"s{i}",
                "dataset": "d",
                "level": lv,
                "side": "left" if i % 2 else "right",
                "trajectory": f"s{i}/{lv}",
                "repeat": 0,
                "init": "random",
                "inputs": "ap",
                "seed": i,
                "grade": g,
                "acceptable": g in "AB",
                "breach_mm": 0.0,
                "breach_direction": "",
                "extra_pedicular": False,
                "inserted": ins,
                "entry_mm": e,
                "angle_deg": 2 * e,
                "depth_mm": 30.0,
                "target_mm": e + 1.0,
                "depth_error_mm": -8.0 if i == 1 else 0.5,  # the second rollout stops 8 mm short
                "complete": g in "AB" and i != 1,
                "steps": 10,
                "post_insertion_updates": 0,
                "reached_depth": True,
                "seconds": 0.1,
            }
        )
    return out


def test_summary_and_levels_match_hand_counts(tmp_path):
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    write_table(_rows("AABE", ["L1", "L1", "L2", "L2"], [1.0, 2.0, 3.0, 6.0], [True, True, True, False]), str(a), {})
    write_table(_rows("CC", ["T8", "T8"], [4.0, 4.0]), str(b), {})
    df = load([str(a), str(b)])
    s = summary(df)
    assert s.loc["a", "n"] == 4 and s.loc["a", "acceptable %"] == pytest.approx(75.0)
    assert s.loc["a", "% A"] == pytest.approx(50.0) and s.loc["a", "% E"] == pytest.approx(25.0)
    assert s.loc["a", "entry mm"] == pytest.approx(2.0) and s.loc["a", "angle deg"] == pytest.approx(
        4.0
    )  # inserted only
    assert s.loc["a", "not inserted %"] == pytest.approx(25.0) and s.loc["b", "% C"] == pytest.approx(100.0)
    assert s.loc["a", "complete %"] == pytest.approx(50.0)  # A (complete), A (8 mm short), B (complete), E
    assert s.loc["a", "target mm"] == pytest.approx(3.0) and s.loc["b", "complete %"] == 0.0  # inserted only
    over = df.copy()  # the first rollout 7 mm past the target, after running to its 10-step budget
    over.loc[0, "depth_error_mm"], over["max_steps"] = 7.0, [10, 40, 40, 40, 40, 40]
    over.loc[0, "post_insertion_updates"] = 4
    o = summary(over)
    assert o.loc["a", "overshoot %"] == pytest.approx(25.0) and o.loc["b", "overshoot %"] == 0.0
    assert o.loc["a", "to budget %"] == pytest.approx(25.0) and o.loc["a", "post-insertion updates"] == 1.0
    old = df.drop(columns=["complete", "target_mm", "depth_error_mm"])  # a table from before complete existed
    assert summary(old)["complete %"].isna().all() and summary(old).loc["a", "acceptable %"] == pytest.approx(75.0)
    lv = grades_by_level(df[df["eval"] == "a"])
    assert list(lv.index) == ["L1", "L2"] and lv.loc["L1", "A"] == 100.0 and lv.loc["L2", "B"] == 50.0
    f = figures_by_level(df[df["eval"] == "a"])  # L1: A, A (8 mm short); L2: B, E (not inserted)
    assert list(f.index) == ["L1", "L2"] and list(f["n"]) == [2, 2]
    assert list(f["acceptable %"]) == [100.0, 50.0] and list(f["complete %"]) == [50.0, 50.0]
    assert list(f["entry mm"]) == [1.5, 3.0] and list(f["angle deg"]) == [3.0, 6.0]  # inserted only
    assert list(f["not inserted %"]) == [0.0, 50.0]
    path = write_report([str(a), str(b)], str(tmp_path / "rep"))
    text = path.read_text()
    assert (
        "| a | 4 | 75.00 |" in text
        and (tmp_path / "rep" / "grades.png").exists()
        and (tmp_path / "rep" / "levels-b.png").exists()
    )
    assert "## a: figures per level" in text and "| L2 | 2 | 50.0 | 50.0 | 3.0 | 6.0 | 50.0 |" in text
    assert (
        isinstance(pd.read_parquet(a).grade.dtype, pd.CategoricalDtype)
        and EVAL_SCHEMA.field("seed").type == pa.uint64()
    )


def test_eval_tables_with_one_stem_get_their_folders_names(tmp_path):
    paths = []
    for run, g in (("run-a", "AA"), ("run-b", "EE")):
        (tmp_path / run).mkdir()
        paths.append(str(tmp_path / run / "test.parquet"))
        write_table(_rows(g, ["L1", "L2"], [1.0, 2.0]), paths[-1], {})
    s = summary(load(paths[::-1]))
    assert list(s.index) == ["run-b/test", "run-a/test"]  # in the order given
    assert s.loc["run-a/test", "acceptable %"] == 100.0 and s.loc["run-b/test", "acceptable %"] == 0.0


def test_levels_table_has_the_counts(tmp_path):
    a = tmp_path / "a.parquet"
    write_table(_rows("AAABE", ["L1", "L1", "L1", "T12", "T12"], [1.0] * 5), str(a), {})
    lv = grades_by_level(load([str(a)]))
    assert list(lv.columns) == ["n", "A", "B", "C", "D", "E"] and list(lv.index) == ["T12", "L1"]
    assert lv["n"].tolist() == [2, 3] and lv.loc["T12", "B"] == 50.0
    text = write_report([str(a)], str(tmp_path / "rep")).read_text()
    assert "| level | n | A | B | C | D | E |" in text and "| L1 | 3 | 100.0 | 0.0 |" in text


def _draw(fig):
    fig.canvas.draw()
    return fig.canvas.get_renderer()


def _no_overlap(boxes, what: str) -> None:
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert not a.overlaps(b), f"Expected {what} apart. Got {a} and {b} overlapping instead."


def _legend_clear(fig, ax, artists) -> None:
    """The legend of ``ax`` lies in the figure and covers none of ``artists`` (window extents)."""
    r = _draw(fig)
    box = ax.get_legend().get_window_extent(r)
    assert fig.bbox.contains(box.x0, box.y0) and fig.bbox.contains(box.x1, box.y1)
    for a in artists:
        assert not box.overlaps(a.get_window_extent(r)), f"Expected the legend clear of {a}. Got it over it."


def _bars(ax):
    return [p for c in ax.containers for p in c.patches if p.get_height() > 0]


def _legend_texts(ax) -> set[str]:
    return {t.get_text() for t in ax.get_legend().get_texts()}


def test_bar_legends_cover_no_bar_and_every_series_is_in_them(tmp_path):
    paths = []
    for name, g in (("run-a", "AAAA"), ("run-b", "ABCDE"), ("run-c", "EEEE")):
        paths.append(str(tmp_path / f"{name}.parquet"))
        write_table(_rows(g, ["T4", "T5", "L1", "L1", "L2"][: len(g)], [1.0] * len(g)), paths[-1], {})
    df = load(paths)
    fig = grades_figure(summary(df))
    try:
        (ax,) = fig.axes
        assert {c.get_label() for c in ax.containers} == _legend_texts(ax) == set("ABCDE")
        _legend_clear(fig, ax, [ax, *_bars(ax), *ax.texts])  # outside the axes
        assert [t.get_text() for t in ax.get_xticklabels()] == [
            "run-a\nn=4\ncomplete 75 %",  # the second rollout of each table stops short (see _rows)
            "run-b\nn=5\ncomplete 20 %",
            "run-c\nn=4\ncomplete 0 %",
        ]
    finally:
        plt.close(fig)
    lv = grades_by_level(df[df["eval"] == "run-b"])
    fig = levels_figure("run-b", lv)
    try:
        (ax,) = fig.axes
        assert {c.get_label() for c in ax.containers} == _legend_texts(ax) == set("ABCDE")
        _legend_clear(fig, ax, [ax, *_bars(ax), *ax.texts])  # outside the axes
        counts = [t.get_text() for t in ax.texts if t.get_gid() == "bar-n"]
        assert counts == ["n=1", "n=1", "n=2", "n=1"]  # T4, T5, L1, L2
    finally:
        plt.close(fig)


def test_box_plots_are_readable_with_n_per_box(tmp_path):
    levels = ["T4", "T5", "T6", "T7", "T8", "T9", "T10", "T11", "T12", "L1", "L2", "L3"]
    paths, counts = [], {}
    rng = np.random.default_rng(0)
    for j, name in enumerate(("landmarks-test-center", "act-test", "noisy-expert-4-test")):
        lv = [lv for i, lv in enumerate(levels) for _ in range(2 + (i + j) % 4)]
        counts[name] = {k: lv.count(k) for k in levels}
        paths.append(str(tmp_path / f"{name}.parquet"))
        write_table(_rows("A" * len(lv), lv, list(rng.uniform(0, 10, len(lv)))), paths[-1], {})
    df = load(paths)
    fig = entry_angle_figure(df[df.inserted])
    try:
        w, h = fig.get_size_inches()
        assert 8 <= w <= 30 and h <= 12, f"Expected a sensible size. Got {w:.1f} x {h:.1f} in instead."
        r = _draw(fig)
        entry_level = fig.axes[0]
        texts = [t.get_text() for t in entry_level.texts if t.get_gid() == "box-n"]
        want = [f"n={counts[e][k]}" for e in counts for k in levels]
        assert sorted(texts) == sorted(want) and len(texts) == 36
        for ax in fig.axes:
            _no_overlap([t.get_window_extent(r) for t in ax.get_xticklabels() if t.get_text()], "tick labels")
            ns = [t.get_window_extent(r) for t in ax.texts if t.get_gid() == "box-n"]
            _no_overlap(ns, "n labels")
            boxes = [p.get_window_extent(r) for p in ax.patches]
            assert len(boxes) == len(ns) and all(not n.overlaps(b) for n in ns for b in boxes)
            assert min(b.width for b in boxes) >= 8, "Expected boxes at least 8 px wide."
        legend = fig.axes[0].get_legend()
        assert {t.get_text() for t in legend.get_texts()} >= set(counts)
        box = legend.get_window_extent(r)
        assert all(not box.overlaps(ax.get_window_extent(r)) for ax in fig.axes)
    finally:
        plt.close(fig)


def test_loss_plot_has_axis_labels_and_a_legend_of_every_curve():
    from xspine_model.training.train import loss_figure

    log = pd.DataFrame(
        {
            "epoch": [0, 1, 2],
            "step": [10, 20, 30],
            "train_loss": [3.0, 2.0, 1.0],
            "train_l1": [1.0, 0.8, 0.5],
            "train_kl": [2.0, 1.2, 0.5],
            "val_loss": [3.5, 2.5, 1.5],
            "val_l1": [1.1, 0.9, 0.7],
            "val_kl": [float("nan")] * 3,
            "lr": [1e-4] * 3,
            "seconds": [1.0] * 3,
        }
    )
    fig = loss_figure(log)
    try:
        (ax,) = fig.axes
        assert "step" in ax.get_xlabel() and "loss" in ax.get_ylabel() and ax.get_yscale() == "log"
        labels = [ln.get_label() for ln in ax.get_lines()]
        assert labels == ["train loss", "val loss", "train l1", "val l1", "train kl"]  # val kl: no values
        assert set(labels) == _legend_texts(ax)
        _legend_clear(fig, ax, [ax])
    finally:
        plt.close(fig)


def test_report_on_a_damaged_or_foreign_table_is_one_line_naming_the_file(tmp_path):
    from typer.testing import CliRunner

    from xspine_model.cli import app

    good = tmp_path / "good.parquet"
    write_table(_rows("AB", ["L1", "L2"], [1.0, 2.0]), str(good), {})
    cut = tmp_path / "cut.parquet"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])  # truncated
    foreign = tmp_path / "foreign.parquet"
    pd.DataFrame({"x": [1, 2]}).to_parquet(foreign)
    runner = CliRunner()
    for path, needle in ((cut, "unreadable file"), (foreign, "without grade, level, side")):
        r = runner.invoke(app, ["report", str(good), str(path), "--out", str(tmp_path / "rep")])
        assert r.exit_code == 1, r.output
        lines = [ln for ln in r.output.splitlines() if ln.strip()]
        assert len(lines) == 1 and needle in lines[0] and str(path) in lines[0] and "Traceback" not in r.output
