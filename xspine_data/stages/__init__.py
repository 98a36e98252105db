"""The pipeline's stages, in order: the one list of them.

Each module carries its whole contract (``stages.base``): name, code
version, table schemas, params, unit planner and ``run``. Adding a stage is
a module here plus its line in ``STAGES``.

Another package may add stages whose inputs lie outside the manifest (a
policy checkpoint: ``xspine_model.dagger.corrections``). It names their modules
under the entry-point group ``xspine.stages``; ``get`` finds them, so that
a worker process can too, and ``xspine_data.pipeline.build_stage`` builds
one with params its caller gives. ``xspine-data build`` never runs them
and never rewrites their tables. So this package imports nothing of theirs.
"""

from __future__ import annotations

from importlib import import_module, metadata
from types import ModuleType

import pyarrow as pa

from . import episodes, import_ct, plan, splits, ssm

#: Stages in dependency order: a stage's units may use the outputs of those before it.
STAGES: tuple[ModuleType, ...] = (import_ct, ssm, plan, episodes, splits)
NAMES: tuple[str, ...] = tuple(s.NAME for s in STAGES)


PLUGIN_GROUP = "xspine.stages"


def plugins() -> dict[str, str]:
    """Stages other installed packages add: name -> module (entry points of ``PLUGIN_GROUP``)."""
    return {e.name: e.value for e in metadata.entry_points(group=PLUGIN_GROUP) if e.name not in NAMES}


def get(name: str) -> ModuleType:
    """A pipeline stage's module, or a plugin stage's (imported on first use)."""
    if name in NAMES:
        return STAGES[NAMES.index(name)]
    found = plugins()
    if name not in found:
        from ..errors import NotFoundError, closest

        known = [*NAMES, *found]
        raise NotFoundError(f"Expected a stage in {known}. Got {name!r} instead.{closest(name, known)}")
    return import_module(found[name])


def schemas() -> dict[str, pa.Schema]:
    """Every manifest table's schema, in stage order."""
    return {table: schema for s in STAGES for table, schema in s.SCHEMAS.items()}


def stage_of_table(table: str) -> str:
    """The stage whose objects a table's ``key`` column names (a table no stage writes: its own name)."""
    return next((s.NAME for s in STAGES if table in s.SCHEMAS), table)
