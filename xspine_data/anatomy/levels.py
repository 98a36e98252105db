"""Vertebral levels and TotalSegmentator label maps.

xspine stores labels with TotalSegmentator **v2** ids whatever map the input
used (v2 is the current default of TotalSegmentator's ``total`` task), so a
label volume in a subject store reads the same way as a v2 ``--ml`` file.
"""

from __future__ import annotations

import re

from ..errors import ConfigError

#: Levels the procedure covers, cranial to caudal.
PROCEDURE_LEVELS: tuple[str, ...] = tuple([f"T{k}" for k in range(1, 13)] + [f"L{k}" for k in range(1, 6)])
#: Every vertebra TotalSegmentator segments, cranial to caudal.
ALL_LEVELS: tuple[str, ...] = tuple([f"C{k}" for k in range(1, 8)] + list(PROCEDURE_LEVELS) + ["S1"])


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


#: level name -> label id, per TotalSegmentator label map.
LABEL_MAPS: dict[str, dict[str, int]] = {"v2": _v2_ids(), "v1": _v1_ids()}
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


def level_index(level: str) -> int:
    """Position of a level in :data:`ALL_LEVELS` (cranial = small)."""
    try:
        return ALL_LEVELS.index(level)
    except ValueError:
        raise ConfigError(f"Expected a vertebral level such as T12 or L1. Got {level!r} instead.") from None


def parse_levels(spec: str) -> tuple[str, ...]:
    """Parse ``"T11-L2"``, ``"T1-L5"``, ``"L1"`` or ``"T4,T5,L1"`` into levels.

    Ranges are inclusive and run cranial to caudal; only procedure levels
    (T1-L5) are accepted.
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
            chosen = list(ALL_LEVELS[i : j + 1])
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
