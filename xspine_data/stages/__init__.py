"""The pipeline's stages, in order: the one list of them.

Each module carries its whole contract (``stages.base``): name, code
version, table schemas, params, unit planner and ``run``. Adding a stage is
a module here plus its line in ``STAGES``.
"""

from __future__ import annotations

from types import ModuleType

import pyarrow as pa

from . import episodes, import_ct, plan, splits, ssm

#: Stages in dependency order: a stage's units may use the outputs of those before it.
STAGES: tuple[ModuleType, ...] = (import_ct, ssm, plan, episodes, splits)
NAMES: tuple[str, ...] = tuple(s.NAME for s in STAGES)


def get(name: str) -> ModuleType:
    return STAGES[NAMES.index(name)]


def schemas() -> dict[str, pa.Schema]:
    """Every manifest table's schema, in stage order."""
    return {table: schema for s in STAGES for table, schema in s.SCHEMAS.items()}


def stage_of_table(table: str) -> str:
    """The stage whose objects a table's ``key`` column names (a table no stage writes: its own name)."""
    return next((s.NAME for s in STAGES if table in s.SCHEMAS), table)
