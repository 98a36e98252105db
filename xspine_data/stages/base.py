"""The stage contract: what a stage module gives the runner, and the units it plans.

A stage is one module in ``xspine_data/stages/`` listed once in
``xspine_data.stages.STAGES`` (the pipeline order). The runner
(``xspine_data.pipeline``) knows a stage only through these names:

``NAME``
    The stage's name: the ``--until`` value, the store's ``objects/<NAME>/``
    folder and the build record's entry.
``VERSION``
    The version of the code that builds its objects, part of every key: bump
    it when the same inputs and params give other outputs.
``SCHEMAS``
    ``{table: pyarrow.Schema}`` of the manifests it writes (built with
    ``xspine_data.store.tables.table_schema``); may be empty.
``params(pipeline)``
    Its parameters, a frozen dataclass of ``xspine_data.config`` with
    ``to_dict()`` (they live there because a pipeline TOML is validated
    whole, before any work).
``plan_units(plan, store, cache)``
    Append its units to ``plan.units``: one ``Unit`` per object, each with
    its ``inputs`` (keys of earlier units, file digests), ``key`` and
    ``payload``; ``mark_cached`` sets the status of a unit whose object
    exists. It sees the units of the earlier stages, built by now.
``run(payload, params, inputs, key, store)``
    Build one unit in a worker process: write its object under ``key`` with
    ``store.write_object`` and return its rows, ``{table: [row, ...]}``.
    Raise ``InputError`` for bad input: the unit fails alone.

And optionally:

``failed_rows(unit)``
    Stand-in rows for a unit that failed (the plan stage gives every pedicle
    a row naming the failure).
``input_file(payload)``
    The input file that an unforeseen failure (a crash) of a unit blames.
``summary(tables)``
    A few counts of its tables for ``status`` (the splits stage: units per split).
``FILLS`` and ``fill(tables, plan)``
    Columns the stage writes into other stages' tables (``{column:
    default}``), reset to the default on every build and then, when the
    stage is built, set by ``fill``, which returns its own tables' rows. The
    splits stage works this way: it has no units.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..config import Pipeline
from ..manifest import Manifest, SubjectInput


@dataclass
class Unit:
    """One unit of work: a stage applied to a subject (import), a level (ssm), a vertebra (plan)
    or a trajectory and repeat (episodes: ``part`` = side/repeat).

    status: cached | build | built | failed | skipped (nothing to build: rows written as they are)."""

    stage: str
    subject: str = ""
    level: str = ""
    part: str = ""
    key: str = ""
    status: str = "build"
    inputs: dict = field(default_factory=dict)
    payload: SubjectInput | str | dict | None = None
    rows: dict | None = None
    error: str | None = None
    file: str | None = None
    traceback: str | None = None
    seconds: float = 0.0  # wall time of the build (built and failed units)

    @property
    def name(self) -> str:
        return "/".join(p for p in (self.subject, self.level, self.part) if p)


@dataclass
class BuildPlan:
    """What a build does. A plugin stage's build (``pipeline.build_stage``) has no manifest or
    pipeline: its caller gives its params, in ``params``."""

    manifest: Manifest | None
    pipeline: Pipeline | None
    stages: tuple[str, ...]
    units: list[Unit]
    #: stage -> subjects whose units of that stage wait on an earlier stage still to build (dry runs)
    pending: dict[str, int] = field(default_factory=dict)
    #: stage -> its params, where they do not come from the pipeline (plugin stages)
    params: dict = field(default_factory=dict)

    def params_of(self, stage: str):
        if stage in self.params:
            return self.params[stage]
        from . import get

        return get(stage).params(self.pipeline)

    def count(self, stage: str, status: str) -> int:
        return sum(1 for u in self.units if u.stage == stage and u.status == status)

    def of(self, stage: str) -> list[Unit]:
        return [u for u in self.units if u.stage == stage]


def mark_cached(u: Unit, store) -> None:
    """Mark ``u`` cached if its object exists (reading its rows), else leave it to build."""
    if not store.has(u.stage, u.key):
        return
    try:
        u.rows = store.read_meta(u.stage, u.key)["rows"]
        u.status = "cached"
    except Exception as e:  # damaged metadata: the object cannot be rewritten, only removed
        u.status, u.file = "failed", store.object_path(u.stage, u.key)
        u.error = f"cached object is damaged ({type(e).__name__}); run xspine-data verify, delete it, rebuild"
