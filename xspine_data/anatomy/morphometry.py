"""Adult vertebral morphometry per level (approximate published adult means).

Values are approximate adult means from the published morphometry tables
(pedicle: Zindrick 1987 / Panjabi 1991-92 style; body and canal: Panjabi).
Ranges in the source are replaced by their midpoints. Levels that the body
table does not list are linearly interpolated over the level index.

The posterior elements (``processes``): transverse-process span tip to tip,
spinous-process length and caudal inclination, and how far the articular
processes reach past the endplates: rounded adult means as anatomy texts and
CT morphometry series describe them (the thoracic spinous inclination
follows the classic "rule of threes"), not one cited table; docs/phantoms.md
lists them beside a real CT's measurements. ``WHOLE_RANGES`` are the plausible
adult ranges of the whole vertebra's width (the transverse span) and height
(superior articular tip to the lowest point of the inferior articular or
spinous process) in the vertebra's own frame, which the phantoms are tested
against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import NotFoundError, closest
from .levels import PROCEDURE_LEVELS

# level: (pedicle width mm, pedicle height mm, transverse angle deg, sagittal angle deg)
_PEDICLE = {
    "T1": (8.5, 9.5, 31.0, 15.0),
    "T2": (7.0, 12.0, 20.0, 18.0),
    "T3": (5.6, 12.0, 16.0, 15.0),
    "T4": (4.6, 11.0, 14.0, 14.0),
    "T5": (4.5, 11.0, 12.0, 13.0),
    "T6": (5.2, 11.0, 11.0, 12.0),
    "T7": (5.5, 11.5, 10.0, 12.0),
    "T8": (5.9, 12.0, 9.0, 12.0),
    "T9": (6.1, 13.0, 8.0, 11.0),
    "T10": (6.3, 15.0, 6.0, 11.0),
    "T11": (7.8, 17.0, 3.0, 10.0),
    "T12": (7.7, 16.0, -5.0, 8.0),
    "L1": (8.7, 15.0, 11.0, 4.0),
    "L2": (8.9, 15.0, 12.0, 3.0),
    "L3": (10.3, 15.0, 14.0, 2.0),
    "L4": (12.9, 15.0, 18.0, 1.0),
    "L5": (16.0, 14.0, 27.5, 0.0),
}

# level: (body width, body depth, body height, canal width, canal depth), mm
_BODY_KNOTS = {
    "T1": (25.0, 16.0, 15.0, 20.0, 15.0),
    "T6": (29.0, 26.0, 18.0, 15.0, 16.0),
    "T12": (40.0, 31.0, 23.0, 20.0, 17.0),
    "L1": (41.0, 32.0, 25.0, 22.0, 18.0),
    "L3": (45.0, 34.0, 25.0, 23.0, 17.0),
    "L5": (49.0, 36.0, 24.0, 26.0, 17.0),
}


# level: (transverse span tip to tip, spinous length from the lamina, spinous caudal inclination deg,
#         superior articular tip above the superior endplate, inferior articular tip below the
#         inferior endplate), mm
_PROCESSES = {
    "T1": (75.0, 40.0, 25.0, 6.0, 9.0),
    "T2": (70.0, 39.0, 33.0, 6.0, 9.0),
    "T3": (66.0, 38.0, 40.0, 6.0, 8.5),
    "T4": (63.0, 38.0, 50.0, 6.0, 8.5),
    "T5": (62.0, 38.0, 57.0, 6.0, 8.5),
    "T6": (62.0, 38.0, 60.0, 6.0, 8.5),
    "T7": (61.0, 38.0, 60.0, 6.0, 8.5),
    "T8": (60.0, 37.0, 58.0, 6.5, 9.0),
    "T9": (59.0, 36.0, 50.0, 7.0, 9.5),
    "T10": (56.0, 32.0, 40.0, 8.0, 10.0),
    "T11": (51.0, 30.0, 28.0, 9.0, 12.0),
    "T12": (47.0, 28.0, 15.0, 10.0, 12.5),
    "L1": (70.0, 27.0, 6.0, 12.0, 13.0),
    "L2": (78.0, 27.0, 5.0, 12.0, 13.0),
    "L3": (88.0, 27.0, 4.0, 12.0, 13.0),
    "L4": (85.0, 26.0, 4.0, 11.0, 12.0),
    "L5": (90.0, 23.0, 0.0, 10.0, 10.0),
}
# spinous process height (cranio-caudal, mm): slender in the thorax, tall and blade-like from T11 down
_SPINOUS_HEIGHT = {**{f"T{k}": 9.0 for k in range(1, 10)}, "T10": 13.0, "T11": 18.0, "T12": 21.0}

#: level: ((width lo, hi), (height lo, hi)), mm, of the whole vertebra in its own frame.
WHOLE_RANGES = {
    **{f"T{k}": ((62.0, 84.0), (32.0, 48.0)) for k in (1, 2)},
    **{f"T{k}": ((54.0, 74.0), (38.0, 60.0)) for k in range(3, 10)},
    "T10": ((50.0, 66.0), (38.0, 56.0)),
    "T11": ((44.0, 60.0), (38.0, 56.0)),
    "T12": ((40.0, 58.0), (40.0, 58.0)),
    "L1": ((60.0, 82.0), (44.0, 60.0)),
    "L2": ((68.0, 90.0), (44.0, 60.0)),
    "L3": ((76.0, 100.0), (44.0, 60.0)),
    "L4": ((74.0, 98.0), (42.0, 58.0)),
    "L5": ((78.0, 102.0), (40.0, 56.0)),
}


@dataclass(frozen=True)
class Processes:
    """Mean sizes (mm) and angles (deg) of one level's posterior elements (see the module docstring)."""

    level: str
    transverse_span: float
    spinous_length: float
    spinous_deg: float
    superior_articular_mm: float
    inferior_articular_mm: float
    spinous_height: float


def processes(level: str) -> Processes:
    """Posterior-element morphometry of one procedure level (T1-L5)."""
    if level not in _PROCESSES:
        raise NotFoundError(f"Expected a level within T1-L5. Got {level!r} instead.{closest(level, _PROCESSES)}")
    return Processes(level, *_PROCESSES[level], _SPINOUS_HEIGHT.get(level, 22.0))


@dataclass(frozen=True)
class LevelMorphometry:
    """Mean sizes (mm) and angles (deg) of one vertebral level.

    ``transverse_deg`` is the medial convergence of the pedicle axis in the
    axial plane (positive: the axis runs towards the midline as it goes
    anterior). ``sagittal_deg`` is the caudal inclination of the axis in the
    sagittal plane relative to the endplates (positive: the axis descends as
    it goes anterior, i.e. the anatomic entry lies cranial to the target).
    """

    level: str
    pedicle_width: float
    pedicle_height: float
    transverse_deg: float
    sagittal_deg: float
    body_width: float
    body_depth: float
    body_height: float
    canal_width: float
    canal_depth: float


def morphometry(level: str) -> LevelMorphometry:
    """Morphometry of one procedure level (T1-L5)."""
    if level not in _PEDICLE:
        raise NotFoundError(f"Expected a level within T1-L5. Got {level!r} instead.{closest(level, _PEDICLE)}")
    idx = PROCEDURE_LEVELS.index(level)
    knots_x = [PROCEDURE_LEVELS.index(k) for k in _BODY_KNOTS]
    knots_y = np.array(list(_BODY_KNOTS.values()))
    body = [float(np.interp(idx, knots_x, knots_y[:, j])) for j in range(knots_y.shape[1])]
    return LevelMorphometry(level, *_PEDICLE[level], *body)


def disc_height_mm(upper: str) -> float:
    """Height (mm) of the disc below procedure level ``upper``: thin in the thorax, thick in the
    lumbar spine (4 mm at T1, 6.5 at T12, 8 at L1, 11 at L5; linear between)."""
    i = PROCEDURE_LEVELS.index(upper)
    return float(np.interp(i, [0, 11, 12, 16], [4.0, 6.5, 8.0, 11.0]))


# Cervical bodies (C3-C7 means; C1/C2 are atypical but of the same order) and S1.
_OTHER_BODIES = {"C": (17.0, 16.0, 14.0), "S1": (50.0, 34.0, 28.0)}


def expected_vertebra_volume_ml(level: str) -> float:
    """Rough whole-vertebra volume (ml): an elliptic-cylinder body times a
    factor for the posterior elements. Only used to tell label maps apart,
    where a wrong map is off by a factor of two or more."""
    if level in _PEDICLE:
        m = morphometry(level)
        w, d, h = m.body_width, m.body_depth, m.body_height
    elif level.startswith("C"):
        w, d, h = _OTHER_BODIES["C"]
    else:
        w, d, h = _OTHER_BODIES["S1"]
    return 1.8 * np.pi / 4 * w * d * h / 1000.0
