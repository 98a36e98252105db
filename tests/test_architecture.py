"""Adding a stage is one file plus one registry line: docs/architecture.md's worked example, built."""

import importlib.util

import numpy as np
from helpers import REPO, TINY_MANIFEST, TINY_PIPELINE

from xspine_data import stages
from xspine_data.anatomy.levels import LABEL_MAPS
from xspine_data.pipeline import build, store_status, verify
from xspine_data.store import Store


def _example_stage():
    spec = importlib.util.spec_from_file_location("density_stage", REPO / "docs" / "examples" / "density_stage.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_worked_example_stage_builds_caches_and_is_known_everywhere(tmp_path, monkeypatch):
    density = _example_stage()
    order = (stages.import_ct, density, stages.ssm, stages.plan, stages.episodes, stages.splits)
    monkeypatch.setattr(stages, "STAGES", order)  # the one registry line
    monkeypatch.setattr(stages, "NAMES", tuple(s.NAME for s in order))
    root = tmp_path / "s"
    res = build(str(TINY_MANIFEST), str(TINY_PIPELINE), str(root), until="density", workers=1)
    assert res.ok, res.record
    st = Store(root)
    rows = st.read_table("density").to_pylist()
    assert len(rows) == st.read_table("vertebrae").num_rows > 0
    for r in rows:  # against the import object, read here independently
        g = st.open_object(
            "import",
            next(
                v["key"]
                for v in st.read_table("vertebrae").to_pylist()
                if v["subject"] == r["subject"] and v["level"] == r["level"]
            ),
        )
        hu = np.asarray(g["ct"][...])[np.asarray(g["labels"][...]) == LABEL_MAPS["v2"][r["level"]]]
        assert r["mean_hu"] == hu.astype(np.float64).mean()
    again = build(str(TINY_MANIFEST), str(TINY_PIPELINE), str(root), until="density", workers=1)
    assert not again.record["stages"]["density"]["built"] and len(again.record["stages"]["density"]["reused"]) == len(
        rows
    )
    assert store_status(st)["stages"]["density"]["built"] == len(rows)
    assert verify(st) == []


def test_every_registered_stage_carries_the_whole_contract():
    import pyarrow as pa

    from xspine_data.config import load_pipeline

    pipeline = load_pipeline()
    assert len(set(stages.NAMES)) == len(stages.NAMES) == len(stages.STAGES)
    for mod in stages.STAGES:
        assert isinstance(mod.NAME, str) and isinstance(mod.VERSION, str), mod
        assert all(
            isinstance(s, pa.Schema) and s.metadata[b"xspine.table"].decode() == t for t, s in mod.SCHEMAS.items()
        )
        assert callable(mod.plan_units) and hasattr(mod.params(pipeline), "to_dict"), mod
        assert callable(getattr(mod, "run", None)) or hasattr(mod, "fill"), mod  # splits: no units, no run
        assert hasattr(mod, "fill") == hasattr(mod, "FILLS"), mod
    tables = [t for mod in stages.STAGES for t in mod.SCHEMAS]
    assert len(tables) == len(set(tables))  # a table has one writer
