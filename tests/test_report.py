"""xspine-model report: its tables against hand counts, and the files it writes."""

import pandas as pd
import pyarrow as pa
import pytest

from xspine_model.evaluate import EVAL_SCHEMA, write_table
from xspine_model.report import grades_by_level, load, summary, write_report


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
    lv = grades_by_level(df[df["eval"] == "a"])
    assert list(lv.index) == ["L1", "L2"] and lv.loc["L1", "A"] == 100.0 and lv.loc["L2", "B"] == 50.0
    path = write_report([str(a), str(b)], str(tmp_path / "rep"))
    text = path.read_text()
    assert (
        "| a | 4 | 75.00 |" in text
        and (tmp_path / "rep" / "grades.png").exists()
        and (tmp_path / "rep" / "levels-b.png").exists()
    )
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
