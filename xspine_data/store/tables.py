"""Manifest tables: explicit pyarrow schemas with a schema version.

Strings that repeat (subject, dataset, level, side, split, stage) are
dictionary-encoded, so they come back from pandas as categoricals. Points are
fixed-size lists of three float64 in world RAS+ mm.
"""

from __future__ import annotations

import pyarrow as pa

SCHEMA_VERSION = "1"

_cat = pa.dictionary(pa.int32(), pa.string())
_xyz = pa.list_(pa.float64(), 3)


def _schema(name: str, fields: list[tuple[str, pa.DataType]], doc: str) -> pa.Schema:
    return pa.schema(fields, metadata={"xspine.table": name, "xspine.schema_version": SCHEMA_VERSION, "xspine.doc": doc})


SCHEMAS: dict[str, pa.Schema] = {
    "subjects": _schema(
        "subjects",
        [
            ("subject", _cat),
            ("dataset", _cat),
            ("key", pa.string()),
            ("source", pa.string()),  # "phantom:..." URI or "file"
            ("ct_digest", pa.string()),
            ("seg_digest", pa.string()),
            ("label_map", _cat),
            ("label_map_source", pa.string()),
            ("source_shape", pa.list_(pa.int32(), 3)),
            ("source_spacing_mm", _xyz),
            ("source_orientation", pa.string()),  # axis codes of the input, e.g. "LPS"
            ("shape", pa.list_(pa.int32(), 3)),
            ("spacing_mm", pa.float64()),
            ("origin_mm", _xyz),
            ("levels", pa.list_(pa.string())),
            ("n_vertebrae", pa.int32()),
            ("tags", pa.string()),
            ("notes", pa.string()),  # levels skipped and why
            ("stale", pa.bool_()),  # kept from an earlier build because this one failed for the subject
        ],
        "one row per imported subject (stage import)",
    ),
    "vertebrae": _schema(
        "vertebrae",
        [
            ("subject", _cat),
            ("dataset", _cat),
            ("level", _cat),
            ("label", pa.int32()),  # TotalSegmentator v2 id
            ("key", pa.string()),  # the subject store holding its mesh
            ("centroid_mm", _xyz),
            ("bbox_min_mm", _xyz),
            ("bbox_max_mm", _xyz),
            ("volume_ml", pa.float64()),  # mask voxels x voxel volume
            ("mesh_volume_ml", pa.float64()),
            ("mesh_area_mm2", pa.float64()),
            ("n_vertices", pa.int32()),
            ("n_faces", pa.int32()),
            ("watertight", pa.bool_()),
            ("truncated", pa.bool_()),  # mask touches the input image's border
            ("dropped_fragment_ml", pa.float64()),  # mask outside its largest component
            ("stale", pa.bool_()),  # kept from an earlier build because this one failed for the subject
        ],
        "one row per imported vertebra, T1-L5 (stage import)",
    ),
}


def to_table(name: str, rows: list[dict]) -> pa.Table:
    """Rows (dicts) -> a table of the named schema; unknown or missing columns are errors."""
    schema = SCHEMAS[name]
    for r in rows:
        extra = set(r) - set(schema.names)
        missing = set(schema.names) - set(r)
        if extra or missing:
            raise ValueError(f"Expected the columns of table {name!r}. Got extra {sorted(extra)}, missing {sorted(missing)} instead.")
    cols = {f.name: pa.array([r[f.name] for r in rows], type=f.type) for f in schema}
    return pa.table(cols, schema=schema)
