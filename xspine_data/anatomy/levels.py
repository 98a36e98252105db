"""Vertebral levels and the label maps of TotalSegmentator and VerSe.

xspine stores labels with TotalSegmentator **v2** ids whatever map the input
used (v2 is the current default of TotalSegmentator's ``total`` task), so a
label volume in a subject store reads the same way as a v2 ``--ml`` file.

Transitional vertebrae: VerSe annotates a 13th thoracic (T13, label 28) and
a 6th lumbar vertebra (L6, label 25). TotalSegmentator has no class for
them, so the store gives them ids past its last class (:data:`STORE_IDS`:
T13 118, L6 119). They keep their names in every table and are planned as
the level they border (:data:`TRANSITIONAL`: T13 as T12, L6 as L5), whose
shape model has the nearest anatomy.
"""

from __future__ import annotations

import re

from ..errors import ConfigError

#: Levels the procedure covers, cranial to caudal.
PROCEDURE_LEVELS: tuple[str, ...] = tuple([f"T{k}" for k in range(1, 13)] + [f"L{k}" for k in range(1, 6)])
#: Transitional vertebra -> the level it is planned as (its neighbour).
TRANSITIONAL: dict[str, str] = {"T13": "T12", "L6": "L5"}
#: The procedure's levels with the transitional ones in their places, cranial to caudal.
SPINE_LEVELS: tuple[str, ...] = tuple(
    [f"T{k}" for k in range(1, 13)] + ["T13"] + [f"L{k}" for k in range(1, 6)] + ["L6"]
)
#: Every vertebra xspine names (TotalSegmentator's and the transitional ones), cranial to caudal.
ALL_LEVELS: tuple[str, ...] = tuple([f"C{k}" for k in range(1, 8)] + list(SPINE_LEVELS) + ["S1"])
#: The standard levels (no transitional ones), cranial to caudal: what level ranges run over.
_STANDARD_LEVELS: tuple[str, ...] = tuple(lv for lv in ALL_LEVELS if lv not in TRANSITIONAL)


def _v2_ids() -> dict[str, int]:
    ids = {f"C{k}": 51 - k for k in range(1, 8)}
    ids.update({f"T{k}": 44 - k for k in range(1, 13)})
    ids.update({f"L{k}": 32 - k for k in range(1, 6)})
    ids["S1"] = 26
    return ids


def _v1_ids() -> dict[str, int]:
    ids = {f"C{k}": 42 - k for k in range(1, 8)}
    ids.update({f"T{k}": 35 - k for k in range(1, 13)})
    ids.update({f"L{k}": 23 - k for k in range(1, 6)})
    return ids  # v1 has no S1 class


def _verse_ids() -> dict[str, int]:
    ids = {f"C{k}": k for k in range(1, 8)}
    ids.update({f"T{k}": 7 + k for k in range(1, 13)})
    ids.update({f"L{k}": 19 + k for k in range(1, 7)})  # L6 = 25
    ids.update({"S1": 26, "T13": 28})  # VerSe's 26 is the sacrum (read as S1), 27 the coccyx
    return ids


#: level name -> label id, per TotalSegmentator label map.
LABEL_MAPS: dict[str, dict[str, int]] = {"v2": _v2_ids(), "v1": _v1_ids()}
#: level name -> label id in VerSe's vertebra masks (``*_seg-vert_msk.nii.gz``).
VERSE_IDS: dict[str, int] = _verse_ids()
#: VerSe labels that name no vertebra xspine keeps (27: the coccyx).
VERSE_OTHER_IDS: dict[int, str] = {27: "coccyx"}
#: level name -> label id in a subject store: TotalSegmentator v2, plus the transitional vertebrae.
STORE_IDS: dict[str, int] = {**LABEL_MAPS["v2"], "T13": 118, "L6": 119}
#: sacrum id per map (used to infer the map of a file without a label table).
SACRUM_ID = {"v2": 25, "v1": 92}
SPINAL_CORD_V2 = 79


def structure_name(level: str) -> str:
    """TotalSegmentator's class name of a vertebra, e.g. ``vertebrae_L1``."""
    return f"vertebrae_{level}"


def level_from_structure(name: str) -> str | None:
    """``vertebrae_L1`` -> ``L1``; anything that is not a vertebra -> None."""
    m = re.fullmatch(r"vertebrae_([CTLS]\d{1,2})", name)
    if m and m.group(1) in ALL_LEVELS:
        return m.group(1)
    return None


def planned_as(level: str) -> str:
    """The level whose shape model plans ``level``: itself, or a transitional vertebra's neighbour."""
    return TRANSITIONAL.get(level, level)


def procedure_index(level: str) -> int:
    """Position in :data:`PROCEDURE_LEVELS` (T1 = 0 ... L5 = 16) of the level ``level`` is planned
    as (a transitional vertebra counts as its neighbour); refused outside T1-L5."""
    name = planned_as(str(level))
    if name not in PROCEDURE_LEVELS:
        raise ConfigError(f"Expected a treated level in T1-L5. Got {level!r} instead.")
    return PROCEDURE_LEVELS.index(name)


def with_transitional(levels: tuple[str, ...]) -> tuple[str, ...]:
    """``levels`` plus the transitional vertebrae planned as one of them, cranial to caudal."""
    extra = [t for t, near in TRANSITIONAL.items() if near in levels and t not in levels]
    return tuple(sorted((*levels, *extra), key=ALL_LEVELS.index))


def level_index(level: str) -> int:
    """Position of a standard level in the anatomical order (cranial = small)."""
    try:
        return _STANDARD_LEVELS.index(level)
    except ValueError:
        raise ConfigError(f"Expected a vertebral level such as T12 or L1. Got {level!r} instead.") from None


def parse_levels(spec: str) -> tuple[str, ...]:
    """Parse ``"T11-L2"``, ``"T1-L5"``, ``"L1"`` or ``"T4,T5,L1"`` into levels.

    Ranges are inclusive and run cranial to caudal; only procedure levels
    (T1-L5) are accepted. Transitional vertebrae are not named here: the
    import keeps T13 and L6 wherever it keeps T12 and L5 (:func:`with_transitional`).
    """
    out: list[str] = []
    for part in str(spec).replace(" ", "").split(","):
        if not part:
            continue
        ends = part.split("-")
        if len(ends) == 1:
            chosen = [ends[0]]
        elif len(ends) == 2:
            i, j = level_index(ends[0]), level_index(ends[1])
            if i > j:
                raise ConfigError(f"Expected a cranial-to-caudal level range such as T11-L2. Got {part!r} instead.")
            chosen = list(_STANDARD_LEVELS[i : j + 1])
        else:
            raise ConfigError(f"Expected a level range such as T11-L2. Got {part!r} instead.")
        for lv in chosen:
            if lv not in PROCEDURE_LEVELS:
                raise ConfigError(f"Expected levels within T1-L5. Got {lv!r} in {spec!r} instead.")
            if lv not in out:
                out.append(lv)
    if not out:
        raise ConfigError(f"Expected at least one level. Got {spec!r} instead.")
    return tuple(sorted(out, key=level_index))
