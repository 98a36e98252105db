"""Trajectory annotations from 3D Slicer markups JSON (``.mrk.json``).

Slicer (>= 4.11) writes one JSON file per markups node::

    {"@schema": ".../markups-schema-v1.0.3.json#",
     "markups": [{"type": "Line" | "Fiducial" | ..., "name": "left",
                  "coordinateSystem": "LPS" | "RAS", "coordinateUnits": "mm",
                  "controlPoints": [{"label": "...", "position": [x, y, z], ...}]}]}

Two ways of annotating a vertebra's trajectories are read:

- **Lines** named ``left`` / ``right`` (case-insensitive), two
  control points each: the first is the entry, the second the target.
- **Point lists** (``Fiducial``) whose control points are labelled
  ``left_entry``, ``left_target``, ``right_entry``, ``right_target``
  (spaces or hyphens for the underscore, any case).

Positions are returned in world RAS+ mm (Slicer's files default to LPS).
Anything else (other units, a side given twice, a side incomplete) is an
error naming the file.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..errors import InputError

SIDES = ("left", "right")
_SIDE_ALIASES = {"left": "left", "right": "right"}  # not "L": Slicer names new lines L, L_1, ...


def read_trajectories(path: str | Path, subject: str | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """side -> (entry, target), each (3,) float64 world RAS+ mm, for the sides the file annotates."""
    path = Path(path)
    fail = lambda msg: InputError(msg, subject=subject, file=str(path))  # noqa: E731
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise fail("annotation file does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise fail(f"not a readable markups JSON ({type(e).__name__}: {e})") from None
    markups = doc.get("markups") if isinstance(doc, dict) else None
    if not isinstance(markups, list):
        raise fail('expected a Slicer markups file with a "markups" list')
    points: dict[str, dict[str, np.ndarray]] = {s: {} for s in SIDES}
    for m in markups:
        kind = str(m.get("type", ""))
        ras = _to_ras(m, fail)
        if kind == "Line":
            side = _SIDE_ALIASES.get(str(m.get("name", "")).strip().lower())
            if side is None:
                raise fail(f"expected a line named left or right. Got {m.get('name')!r} instead")
            if len(ras) != 2:
                raise fail(f"expected 2 control points on line {side!r} (entry, target). Got {len(ras)} instead")
            _put(points, side, "entry", ras[0][1], fail)
            _put(points, side, "target", ras[1][1], fail)
        elif kind == "Fiducial":
            for label, p in ras:
                m_ = re.fullmatch(r"(left|right)[ _-]+(entry|target)", label.strip().lower())
                if m_ is None:
                    raise fail(f"expected point labels like left_entry or right_target. Got {label!r} instead")
                _put(points, _SIDE_ALIASES[m_.group(1)], m_.group(2), p, fail)
        else:
            raise fail(f"expected Line or Fiducial markups. Got {kind!r} instead")
    out = {}
    for side, pts in points.items():
        if len(pts) == 1:
            raise fail(f"side {side!r} has an {next(iter(pts))} but no {'target' if 'entry' in pts else 'entry'}")
        if len(pts) == 2:
            if np.linalg.norm(pts["target"] - pts["entry"]) < 1.0:
                raise fail(f"side {side!r}: entry and target are less than 1 mm apart")
            out[side] = (pts["entry"], pts["target"])
    if not out:
        raise fail("no trajectory annotated (expected left/right lines or left_entry ... points)")
    return out


def _to_ras(markup: dict, fail) -> list[tuple[str, np.ndarray]]:
    system = str(markup.get("coordinateSystem", "LPS")).upper()
    if system not in ("LPS", "RAS"):
        raise fail(f"expected coordinateSystem LPS or RAS. Got {system!r} instead")
    units = str(markup.get("coordinateUnits", "mm"))
    if units != "mm":
        raise fail(f"expected coordinateUnits mm. Got {units!r} instead")
    flip = np.array([-1.0, -1.0, 1.0]) if system == "LPS" else np.ones(3)
    out = []
    for cp in markup.get("controlPoints", []):
        p = np.asarray(cp.get("position", []), dtype=np.float64)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise fail(f"control point {cp.get('label', '?')!r} has no finite 3-D position")
        out.append((str(cp.get("label", "")), p * flip))
    return out


def _put(points: dict, side: str, role: str, p: np.ndarray, fail) -> None:
    if role in points[side]:
        raise fail(f"side {side!r} has more than one {role}")
    points[side][role] = p


def write_trajectories(
    path: str | Path, trajectories: dict[str, tuple[np.ndarray, np.ndarray]], system: str = "LPS"
) -> None:
    """Write side -> (entry, target) (world RAS+ mm) as Slicer line markups, as Slicer would."""
    flip = np.array([-1.0, -1.0, 1.0]) if system == "LPS" else np.ones(3)
    markups = []
    for side, (entry, target) in trajectories.items():
        markups.append(
            {
                "type": "Line",
                "coordinateSystem": system,
                "coordinateUnits": "mm",
                "name": side,
                "controlPoints": [
                    {"id": "1", "label": f"{side}-1", "position": (np.asarray(entry) * flip).tolist()},
                    {"id": "2", "label": f"{side}-2", "position": (np.asarray(target) * flip).tolist()},
                ],
            }
        )
    doc = {
        "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#",
        "markups": markups,
    }
    Path(path).write_text(json.dumps(doc, indent=2))
