"""Stage ``density`` (per vertebra): mean and 10th percentile HU inside the vertebra mask.

The worked example of docs/architecture.md: a whole stage in one file. Register it by adding
it to ``xspine_data.stages.STAGES`` (``tests/test_architecture.py`` builds it that way).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from xspine_data.anatomy.levels import LABEL_MAPS
from xspine_data.stages import import_ct
from xspine_data.stages.base import BuildPlan, Unit, mark_cached
from xspine_data.store.hashing import artifact_key
from xspine_data.store.tables import CAT, LEVEL, table_schema

NAME = "density"
VERSION = "1"
SCHEMAS = {
    "density": table_schema(
        "density",
        [
            ("subject", CAT, "subject id"),
            ("dataset", CAT, "dataset name"),
            ("level", LEVEL, "vertebral level, in anatomical order"),
            ("key", pa.string(), "key of the density object"),
            ("mean_hu", pa.float64(), "mean HU inside the vertebra mask"),
            ("p10_hu", pa.float64(), "10th percentile HU inside the mask"),
            ("stale", pa.bool_(), "kept from an earlier build because this one failed for the subject"),
        ],
        "one row per imported vertebra: HU inside its mask (stage density)",
    )
}


def params(pipeline):
    return pipeline.import_  # no params of its own: the import params say what the mask is


def plan_units(plan: BuildPlan, store, cache) -> None:
    imported, _ = import_ct.imported_levels(plan)
    for imp, levels in imported:
        for level in levels:
            u = Unit(NAME, imp.subject, level, payload=imp.payload, inputs={"import": imp.key, "level": level})
            u.key = artifact_key(NAME, VERSION, {}, u.inputs)
            mark_cached(u, store)
            plan.units.append(u)


def run(subject, params, inputs: dict, key: str, store) -> dict[str, list[dict]]:
    g = store.open_object("import", inputs["import"])
    mask = np.asarray(g["labels"][...]) == LABEL_MAPS["v2"][inputs["level"]]
    hu = np.asarray(g["ct"][...])[mask].astype(np.float64)
    row = {
        "subject": subject.subject,
        "dataset": subject.dataset,
        "level": inputs["level"],
        "key": key,
        "mean_hu": float(hu.mean()),
        "p10_hu": float(np.percentile(hu, 10)),
        "stale": False,
    }
    histogram = np.histogram(hu, bins=64, range=(-1024, 3072))[0]
    meta = {"version": VERSION, "params": {}, "inputs": inputs, "rows": {"density": [row]}}
    store.write_object(NAME, key, {"hu_histogram": (histogram, None)}, {"bins": "64 from -1024 to 3072 HU"}, meta)
    return {"density": [row]}
