"""Stage ``splits``: train / val / test, by subject (default) or by episode.

A subject's split is a function of its id and the salt alone: u =
sha256(salt + "/" + id) read as a number in [0, 1), then train if u < train,
val if u < train + val, else test. So it is deterministic, and adding or
removing other subjects never moves it (the shares hold in expectation, not
exactly, for small datasets). ``by = "episode"`` hashes each episode's id
instead (the study's random split over episodes).

No objects: the split is written into the ``split`` column of every table
(subject-level tables get "" when splitting by episode) and into
``splits.parquet``, one row per subject (or episode).
"""

from __future__ import annotations

import hashlib

from ..config import SplitParams

NAME = "splits"
VERSION = "1"
TABLES = ("splits",)
SPLITS = ("train", "val", "test")


def draw(ident: str, salt: str) -> float:
    """u in [0, 1) from the first 8 bytes of sha256(salt/ident)."""
    return int.from_bytes(hashlib.sha256(f"{salt}/{ident}".encode()).digest()[:8], "big") / 2.0**64


def split_of(ident: str, p: SplitParams) -> str:
    u = draw(ident, p.salt)
    return "train" if u < p.train else "val" if u < p.train + p.val else "test"


def assign(tables: dict[str, list[dict]], subjects: list[tuple[str, str]], p: SplitParams) -> list[dict]:
    """Set ``split`` on every row of ``tables`` (in place); return the rows of splits.parquet.

    subjects: (subject, dataset) of the manifest."""
    if p.by == "subject":
        by_subject = {s: split_of(s, p) for s, _ in subjects}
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
                "stale": False,
            }
            for s, d in sorted(subjects)
        ]
    out = []
    for name, rows in tables.items():
        for r in rows:
            if "split" in r:
                r["split"] = split_of(r["episode"], p) if name == "episodes" else ""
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
                        "stale": False,
                    }
                )
    return sorted(out, key=lambda r: r["unit"])
