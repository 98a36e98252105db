"""Manifest tables: explicit pyarrow schemas with a schema version.

Strings that repeat (subject, dataset, level, side, split, stage) are
dictionary-encoded, so they come back from pandas as categoricals. Points are
fixed-size lists of three float64 in world RAS+ mm.
"""

from __future__ import annotations

import pyarrow as pa

SCHEMA_VERSION = "2"  # 2: split columns, episodes and splits tables

#: a repeating string (dictionary-encoded: a pandas categorical)
CAT = pa.dictionary(pa.int32(), pa.string())
#: a point or vector, world RAS+ mm
XYZ = pa.list_(pa.float64(), 3)


def table_schema(name: str, fields: list[tuple[str, pa.DataType]], doc: str) -> pa.Schema:
    """A manifest schema: its fields and the table's name, schema version and one-line doc in its metadata."""
    return pa.schema(
        fields, metadata={"xspine.table": name, "xspine.schema_version": SCHEMA_VERSION, "xspine.doc": doc}
    )


def to_table(schema: pa.Schema, rows: list[dict]) -> pa.Table:
    """Rows (dicts) -> a table of ``schema``; unknown or missing columns are errors."""
    name = schema.metadata[b"xspine.table"].decode()
    for r in rows:
        extra = set(r) - set(schema.names)
        missing = set(schema.names) - set(r)
        if extra or missing:
            raise ValueError(
                f"Expected the columns of table {name!r}. Got extra {sorted(extra)}, missing {sorted(missing)} instead."
            )
    cols = {f.name: pa.array([r[f.name] for r in rows], type=f.type) for f in schema}
    return pa.table(cols, schema=schema)
