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


# The model package's folders, lowest first: a module may import its own folder and those before it.
MODEL_LAYERS = ("datasets", "policies", "config", "training", "evaluation", "dagger", "xray", "cli")


def _imports(path):
    """(module names imported anywhere in ``path``, lazily inside functions too), resolved to absolute names."""
    import ast

    package = ".".join(path.relative_to(REPO).with_suffix("").parts)
    if path.name == "__init__.py":
        package += ".__init__"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: -node.level]
                name = ".".join(base + ([node.module] if node.module else []))
                out.update([name] if node.module else [f"{name}.{a.name}" for a in node.names])
            else:
                out.add(node.module)
    return out


def test_imports_run_one_way_between_and_inside_the_packages():
    """xspine_data never imports xspine_model; inside xspine_model, no folder imports one above it."""
    data = [(p, m) for p in (REPO / "xspine_data").rglob("*.py") for m in _imports(p)]
    assert data and not [(p.name, m) for p, m in data if m.split(".")[0] == "xspine_model"]
    rank = {name: i for i, name in enumerate(MODEL_LAYERS)}
    files = sorted((REPO / "xspine_model").rglob("*.py"))
    top = {p.relative_to(REPO / "xspine_model").parts[0].removesuffix(".py") for p in files} - {"__init__"}
    assert top == set(MODEL_LAYERS)  # every folder has its place
    upward = []
    for p in files:
        here = p.relative_to(REPO / "xspine_model").parts[0].removesuffix(".py")
        for m in _imports(p):
            parts = m.split(".")
            if parts[0] == "xspine_model" and len(parts) > 1 and parts[1] in rank and here in rank:
                if rank[parts[1]] > rank[here]:
                    upward.append(f"{p.relative_to(REPO)} imports {m}")
    assert not upward, upward
