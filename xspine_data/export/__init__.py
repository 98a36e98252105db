"""Export formats for other tools: one module per format, named in ``FORMATS`` (``xspine-data export --format``).

A format module has ``check_out(out, overwrite)``, which refuses an output it would not write
before any work, and ``export(store, out, splits, *, overwrite, on_episode, **options)``, which
writes the store's episodes of ``splits`` (None: all) and returns a summary dict. Adding a format
is one module here and one line in ``FORMATS``.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from ..errors import ConfigError, closest

FORMATS: dict[str, str] = {
    "lerobot": "xspine_data.export.lerobot",  # a LeRobotDataset v3.0 folder (docs/export.md)
}


def format_module(name: str) -> ModuleType:
    """The module of a registered export format (imported on first use)."""
    if name not in FORMATS:
        hint = closest(name, FORMATS)
        raise ConfigError(f"Expected an export format in {sorted(FORMATS)}. Got {name!r} instead.{hint}")
    return importlib.import_module(FORMATS[name])
