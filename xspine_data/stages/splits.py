"""Stage ``splits``: train / val / test, by subject (default) or by episode.

A subject's split is a function of its id and the salt alone: u =
sha256(salt + "/" + id) read as a number in [0, 1), then train if u < train,
val if u < train + val, else test. So it is deterministic, and adding or
removing other subjects never moves it (the shares hold in expectation, not
exactly, for small datasets). ``by = "episode"`` hashes each episode's id
instead (the study's random split over episodes).

Small cohorts: with 3 or more units (subjects, or episodes), no split whose
share is above 0 is left empty. If hashing leaves one empty (val first,
then test, then train), the unit whose draw lies nearest to that split's
interval moves into it, taken from a split that keeps at least one unit
(ties: the smaller id). Only then does a unit's split depend on the others;
where hashing fills every split, nothing moves.

Held-out subjects: a subject whose manifest tags include one of ``[splits]
hold_out`` is test, whatever its draw, and so are all its episodes (after
the small-cohort rule, which sees every subject): a real CT among
phantoms is never trained on, nor chosen by on val. ``held_out`` in
splits.parquet says which.

Only subjects that were imported (with rows in ``subjects``, stale ones
included) are split. No objects: the split is written into the ``split``
column of every table (subject-level tables get "" when splitting by
episode) and into ``splits.parquet``, one row per subject (or episode).
"""

from __future__ import annotations

import hashlib

import pyarrow as pa

from ..config import Pipeline, SplitParams
from ..store.tables import CAT, table_schema
from .base import BuildPlan

NAME = "splits"
VERSION = "1"

SCHEMAS = {
    "splits": table_schema(
        "splits",
        [
            ("unit", pa.string(), "what is split: a subject, or an episode id"),
            ("subject", CAT, "subject id (the manifest's)"),
            ("dataset", CAT, "dataset name (the manifest's)"),
            ("split", CAT, "train | val | test"),
            ("draw", pa.float64(), "u in [0, 1) from sha256(salt/unit)"),
            ("by", CAT, "subject | episode"),
            ("salt", pa.string(), "salt of the hash"),
            ("held_out", pa.bool_(), "test because of a [splits] hold_out tag of its subject, whatever its draw"),
            ("stale", pa.bool_(), "kept from an earlier build because this one failed for its subject"),
        ],
        "one row per subject (or episode): its split (stage splits)",
    ),
}

SPLITS = ("train", "val", "test")


def draw(ident: str, salt: str) -> float:
    """u in [0, 1) from the first 8 bytes of sha256(salt/ident)."""
    return int.from_bytes(hashlib.sha256(f"{salt}/{ident}".encode()).digest()[:8], "big") / 2.0**64


def split_of(ident: str, p: SplitParams) -> str:
    """The split hashing gives ``ident`` (before the small-cohort rule)."""
    u = draw(ident, p.salt)
    return "train" if u < p.train else "val" if u < p.train + p.val else "test"


def split_all(idents: list[str], p: SplitParams) -> dict[str, str]:
    """The split of every unit: hashed, then no split with a share left empty for 3 or more units."""
    out = {i: split_of(i, p) for i in idents}
    if len(out) < 3:
        return out
    bounds = {"train": (0.0, p.train), "val": (p.train, p.train + p.val), "test": (p.train + p.val, 1.0)}
    for s in ("val", "test", "train"):
        if getattr(p, s) <= 0 or s in out.values():
            continue
        counts = {k: list(out.values()).count(k) for k in SPLITS}
        lo, hi = bounds[s]
        donors = [i for i in sorted(out) if counts[out[i]] >= 2]
        moved = min(donors, key=lambda i: max(lo - draw(i, p.salt), draw(i, p.salt) - hi, 0.0))
        out[moved] = s
    return out


def params(pipeline: Pipeline) -> SplitParams:
    return pipeline.splits


def plan_units(plan: BuildPlan, store, cache) -> None:
    """No units: the splits are assigned to the rows when the tables are written (``fill``)."""


#: the column this stage fills in the other stages' tables, and its value before it runs
FILLS = {"split": ""}


def fill(tables: dict[str, list[dict]], plan: BuildPlan) -> dict[str, list[dict]]:
    """Set ``split`` on the rows of ``tables`` (in place); return this stage's table."""
    seen = {r["subject"]: r["dataset"] for r in tables.get("subjects", [])}
    return {"splits": assign(tables, sorted(seen.items()), params(plan.pipeline))}


def tag_set(tags: str | None) -> set[str]:
    """A manifest's tags cell as a set: separated by commas, semicolons or spaces."""
    return {t for t in (tags or "").replace(";", ",").replace(" ", ",").split(",") if t}


def held_out(tables: dict[str, list[dict]], p: SplitParams) -> set[str]:
    """The subjects whose tags include one of ``p.hold_out``."""
    return {r["subject"] for r in tables.get("subjects", []) if tag_set(r.get("tags")) & set(p.hold_out)}


def summary(tables: dict) -> dict[str, int]:
    """Units per split in a written ``splits`` table (for ``status``)."""
    t = tables.get("splits")
    values = t.column("split").to_pylist() if t is not None and "split" in t.column_names else []
    return {s: values.count(s) for s in SPLITS}


def assign(tables: dict[str, list[dict]], subjects: list[tuple[str, str]], p: SplitParams) -> list[dict]:
    """Set ``split`` on every row of ``tables`` (in place); return the rows of splits.parquet.

    subjects: (subject, dataset) of the imported subjects."""
    held = held_out(tables, p)
    if p.by == "subject":
        by_subject = {s: "test" if s in held else split for s, split in split_all([s for s, _ in subjects], p).items()}
        for rows in tables.values():
            for r in rows:
                if "split" in r:
                    r["split"] = by_subject.get(r.get("subject", ""), "")
        return [
            {
                "unit": s,
                "subject": s,
                "dataset": d,
                "split": by_subject[s],
                "draw": draw(s, p.salt),
                "by": p.by,
                "salt": p.salt,
                "held_out": s in held,
                "stale": False,
            }
            for s, d in sorted(subjects)
        ]
    by_episode = split_all([r["episode"] for r in tables.get("episodes", [])], p)
    by_episode.update({r["episode"]: "test" for r in tables.get("episodes", []) if r["subject"] in held})
    out = []
    for name, rows in tables.items():
        for r in rows:
            if "split" in r:
                r["split"] = by_episode[r["episode"]] if name == "episodes" else ""
            if name == "episodes":
                out.append(
                    {
                        "unit": r["episode"],
                        "subject": r["subject"],
                        "dataset": r["dataset"],
                        "split": r["split"],
                        "draw": draw(r["episode"], p.salt),
                        "by": p.by,
                        "salt": p.salt,
                        "held_out": r["subject"] in held,
                        "stale": False,
                    }
                )
    return sorted(out, key=lambda r: r["unit"])
