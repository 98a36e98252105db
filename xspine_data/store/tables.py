"""Manifest tables: explicit pyarrow schemas with a schema version and a doc per column.

Strings that repeat (subject, dataset, side, split, stage) are
dictionary-encoded, so they come back from pandas as categoricals. Columns
of fixed categories (``Categories``: the level, in anatomical order; an
evaluation's grade, A-E) carry all of them, in order, even those no row
holds. Every field has its one-line ``doc`` in its metadata
(``pq.read_schema(path).field(name).metadata[b"doc"]``). Points are
fixed-size lists of three float64 in world RAS+ mm.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import pyarrow as pa

from ..anatomy.levels import ALL_LEVELS

SCHEMA_VERSION = "3"  # 2: split columns, episodes and splits tables; 3: column docs, ordered level categories

#: a repeating string (dictionary-encoded: a pandas categorical)
CAT = pa.dictionary(pa.int32(), pa.string())
#: a point or vector, world RAS+ mm
XYZ = pa.list_(pa.float64(), 3)


@dataclass(frozen=True)
class Categories:
    """A column of fixed categories: stored dictionary-encoded with all ``values``, in order."""

    values: tuple[str, ...]
    ordered: bool = True


#: a vertebral level, cranial to caudal (pandas: an ordered categorical, so levels sort anatomically)
LEVEL = Categories(ALL_LEVELS)


def table_schema(name: str, fields: list[tuple[str, pa.DataType | Categories, str]], doc: str) -> pa.Schema:
    """A manifest schema from (column, type, doc) triples: the table's name, schema version and one-line
    doc in its metadata, each column's doc (and fixed categories) in the field's."""
    out = []
    for column, kind, column_doc in fields:
        meta = {"doc": column_doc}
        if isinstance(kind, Categories):
            meta["categories"] = json.dumps(list(kind.values))
            kind = pa.dictionary(pa.int32(), pa.string(), ordered=kind.ordered)
        out.append(pa.field(column, kind, metadata=meta))
    return pa.schema(out, metadata={"xspine.table": name, "xspine.schema_version": SCHEMA_VERSION, "xspine.doc": doc})


def _column(field: pa.Field, values: list) -> pa.Array:
    cats = (field.metadata or {}).get(b"categories")
    if cats is None:
        return pa.array(values, type=field.type)
    known = json.loads(cats)
    index = {v: i for i, v in enumerate(known)}
    unknown = sorted({v for v in values if v is not None and v not in index})
    if unknown:
        raise ValueError(f"Expected {field.name} in {known}. Got {unknown} instead.")
    codes = pa.array([None if v is None else index[v] for v in values], type=pa.int32())
    return pa.DictionaryArray.from_arrays(codes, pa.array(known, pa.string()), ordered=field.type.ordered)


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
    cols = {f.name: _column(f, [r[f.name] for r in rows]) for f in schema}
    return pa.table(cols, schema=schema)


def columns_markdown(schemas: dict[str, pa.Schema]) -> str:
    """A Markdown reference of every table's columns (name, type, doc), as docs/tables.md holds it."""
    out = []
    for name, schema in schemas.items():
        out += [f"### `{name}`", "", schema.metadata[b"xspine.doc"].decode() + ".", "", "| column | type | meaning |"]
        out.append("|---|---|---|")
        for f in schema:
            meta = f.metadata or {}
            kind = "categorical" if pa.types.is_dictionary(f.type) else str(f.type)
            if b"categories" in meta:
                kind = "ordered categorical" if f.type.ordered else "categorical"
            out.append(f"| `{f.name}` | {kind} | {meta[b'doc'].decode()} |")
        out.append("")
    return "\n".join(out)
