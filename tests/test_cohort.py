"""The learning cohort manifest: phantoms outside the atlas, levels over T1-L5, fractures, non-empty splits."""

from collections import Counter
from pathlib import Path

from xspine_data.anatomy.levels import PROCEDURE_LEVELS
from xspine_data.anatomy.phantom import PhantomSpec
from xspine_data.config import load_pipeline
from xspine_data.manifest import read_manifest
from xspine_data.stages.splits import split_of

REPO = Path(__file__).resolve().parents[1]


def test_cohort_manifest_and_its_splits():
    manifest = read_manifest(REPO / "manifests" / "cohort.csv")
    rows = manifest.subjects
    assert not manifest.errors
    pipeline = load_pipeline(REPO / "pipelines" / "cohort.toml")
    specs = [PhantomSpec.from_uri(r.ct) for r in rows]
    assert 50 <= len(rows) <= 70
    atlas = range(pipeline.ssm.atlas_first_seed, pipeline.ssm.atlas_first_seed + pipeline.ssm.atlas_subjects)
    assert not {s.seed for s in specs} & set(atlas) and len({s.seed for s in specs}) == len(specs)
    levels = Counter(lv for s in specs for lv in s.levels)
    assert set(levels) == set(PROCEDURE_LEVELS) and all(len(s.levels) >= 2 for s in specs)
    fractured = sum(bool(s.fractures) for s in specs) / len(specs)
    assert 0.15 <= fractured <= 0.25  # the stated 20 %
    splits = Counter(split_of(r.subject, pipeline.splits) for r in rows)
    assert set(splits) == {"train", "val", "test"} and all(n > 0 for n in splits.values())
