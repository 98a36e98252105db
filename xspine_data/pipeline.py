"""Planning and executing the stage graph.

A build: read the manifest and the pipeline (errors there stop everything
before any work), plan every unit of every stage up to ``--until`` (its key
from params and input digests; cached if the store has that key), run the
units to build on an executor, then write the manifests and a build record.

Failure isolation: a unit that fails is recorded with its cause and the
others go on. Its subject keeps the rows of its last good build in the
manifests (nothing already built is lost); the build exits 1.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

import pyarrow as pa

from . import __version__
from .anatomy.levels import ALL_LEVELS
from .config import Pipeline, load_pipeline
from .errors import ConfigError, InputError, StoreError, XspineError
from .executor import make_executor
from .manifest import Manifest, SubjectInput, read_manifest
from .stages import import_ct
from .store import Store
from .store.hashing import DigestCache, canonical_json, sha256_text
from .store.tables import to_table

#: Stages in dependency order. Each module has NAME, VERSION, TABLES, unit_inputs, key_for, run.
STAGES = (import_ct,)
STAGE_NAMES = tuple(s.NAME for s in STAGES)


@dataclass
class Unit:
    """One unit of work: a stage applied to one subject (more kinds with later stages)."""

    stage: str
    subject: str
    key: str = ""
    status: str = "build"  # cached | build | built | failed
    inputs: dict = field(default_factory=dict)
    payload: SubjectInput | None = None
    rows: dict | None = None
    error: str | None = None
    file: str | None = None
    traceback: str | None = None


@dataclass
class BuildPlan:
    manifest: Manifest
    pipeline: Pipeline
    stages: tuple[str, ...]
    units: list[Unit]

    def count(self, stage: str, status: str) -> int:
        return sum(1 for u in self.units if u.stage == stage and u.status == status)


def stage_params(pipeline: Pipeline, stage: str):
    return {"import": pipeline.import_}[stage]


def stages_until(until: str | None) -> tuple[str, ...]:
    if until is None:
        return STAGE_NAMES
    if until not in STAGE_NAMES:
        raise ConfigError(f"Expected --until to name a stage in {list(STAGE_NAMES)}. Got {until!r} instead.")
    return STAGE_NAMES[: STAGE_NAMES.index(until) + 1]


def plan_build(manifest: Manifest, pipeline: Pipeline, store: Store, stages: tuple[str, ...], cache: DigestCache) -> BuildPlan:
    """Keys and cache status of every unit; input problems become failed units."""
    units: list[Unit] = []
    for err in manifest.errors:
        units.append(Unit("import", err.subject or "?", status="failed", error=err.cause, file=err.file))
    params = pipeline.import_
    for s in sorted(manifest.subjects, key=lambda s: s.subject):
        u = Unit("import", s.subject, payload=s)
        try:
            u.inputs = import_ct.unit_inputs(s, cache)
        except InputError as e:
            u.status, u.error, u.file = "failed", e.cause, e.file
            units.append(u)
            continue
        u.key = import_ct.key_for(params, u.inputs)
        if store.has("import", u.key):
            try:
                u.rows = store.read_meta("import", u.key)["rows"]
                u.status = "cached"
            except Exception as e:  # damaged metadata: the object cannot be rewritten, only removed
                u.status, u.file = "failed", store.object_path("import", u.key)
                u.error = f"cached object is damaged ({type(e).__name__}); run xspine-data verify, delete it, rebuild"
        units.append(u)
    return BuildPlan(manifest, pipeline, stages, units)


def _run_unit(stage: str, subject: SubjectInput, params, inputs: dict, key: str, store_root: str) -> dict:
    """Executor task: build one unit, return {"rows": ...} or {"error": ...} (never raises)."""
    try:
        store = Store(store_root)
        if stage == "import":
            return {"rows": import_ct.run(subject, params, inputs, key, store)}
        return {"error": f"unknown stage {stage!r}"}
    except InputError as e:
        return {"error": e.cause, "file": e.file}
    except XspineError as e:
        return {"error": str(e)}
    except MemoryError:
        return {"error": "out of memory"}
    except Exception as e:  # a bug or an unforeseen input: record it, keep building the others
        first_line = str(e).splitlines()[0] if str(e) else ""
        return {"error": f"unexpected {type(e).__name__}: {first_line}", "file": subject.ct, "traceback": traceback.format_exc()}


def execute(plan: BuildPlan, store: Store, workers: int | None, on_done: Callable[[Unit], None] | None = None) -> None:
    """Build the units of ``plan`` that need it, in place."""
    todo = [u for u in plan.units if u.status == "build"]
    if not todo:
        return
    params = stage_params(plan.pipeline, "import")
    tasks = [(u.stage, u.payload, params, u.inputs, u.key, store.root) for u in todo]
    executor = make_executor(workers, len(tasks))
    for i, out in executor.map_unordered(_run_unit, tasks):
        u = todo[i]
        if "rows" in out:
            u.status, u.rows = "built", out["rows"]
        else:
            u.status, u.error, u.file, u.traceback = "failed", out["error"], out.get("file"), out.get("traceback")
        if on_done:
            on_done(u)


def write_tables(plan: BuildPlan, store: Store) -> dict[str, int]:
    """Rewrite each stage's manifests from the plan (sorted, deterministic).

    All tables are assembled before the first is written, and each carries
    the same ``xspine.generation`` (a digest of all their rows) in its
    metadata, so a reader can tell tables written together from a mix left
    by an interrupted write; unchanged content gives unchanged bytes."""
    tables, all_rows = {}, {}
    for stage in plan.stages:
        mod = STAGES[STAGE_NAMES.index(stage)]
        failed = {u.subject for u in plan.units if u.stage == stage and u.status == "failed"}
        for table in mod.TABLES:
            rows = []
            for u in plan.units:
                if u.stage == stage and u.rows is not None:
                    rows.extend(_decorate(r, u.payload) for r in u.rows[table])
            rows.extend(_previous_rows(store, table, failed))
            rows.sort(key=lambda r: (r["subject"], ALL_LEVELS.index(r["level"]) if "level" in r else -1))
            tables[table], all_rows[table] = to_table(table, rows), rows
    generation = sha256_text(canonical_json(all_rows)).encode()
    for name, t in tables.items():
        store.write_table(name, t.replace_schema_metadata({**t.schema.metadata, b"xspine.generation": generation}))
    return {name: t.num_rows for name, t in tables.items()}


def _decorate(row: dict, subject: SubjectInput) -> dict:
    """Manifest-level columns (not part of the key) come from the current manifest."""
    row = dict(row, dataset=subject.dataset, stale=False)
    if "tags" in row:
        row["tags"] = subject.tags
    return row


def _previous_rows(store: Store, table: str, subjects: set[str]) -> list[dict]:
    """Last good rows of subjects whose unit failed this time."""
    if not subjects:
        return []
    old = store.read_table(table)
    if old is None:
        return []
    return [dict(r, stale=True) for r in old.to_pylist() if r["subject"] in subjects and store.has("import", r["key"])]


def build_record(plan: BuildPlan, store: Store, started: float, until: str | None) -> dict:
    stages = {}
    for stage in plan.stages:
        us = [u for u in plan.units if u.stage == stage]
        stages[stage] = {
            "planned": len(us),
            "reused": [{"subject": u.subject, "key": u.key} for u in us if u.status == "cached"],
            "built": [{"subject": u.subject, "key": u.key} for u in us if u.status == "built"],
            "failed": [
                {"subject": u.subject, "file": u.file, "cause": u.error, **({"traceback": u.traceback} if u.traceback else {})}
                for u in us
                if u.status == "failed"
            ],
        }
    p = plan.pipeline
    params = {s: stage_params(p, s).to_dict() for s in plan.stages}
    return {
        "xspine_version": __version__,
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "seconds": round(time.time() - started, 3),
        "store": store.root,
        "manifest": plan.manifest.path,
        "pipeline": {"name": p.name, "source": p.source, "params": params, "digest": sha256_text(canonical_json(params))},
        "until": until,
        "stages": stages,
        "ok": not any(u.status == "failed" for u in plan.units),
    }


@dataclass
class BuildResult:
    plan: BuildPlan
    record: dict | None
    tables: dict[str, int]

    @property
    def ok(self) -> bool:
        return not any(u.status == "failed" for u in self.plan.units)


def build(
    manifest: str | None = None,
    pipeline: str | None = None,
    store_root: str = "xspine-store",
    *,
    until: str | None = None,
    workers: int | None = None,
    dry_run: bool = False,
    wait_s: float = 0.0,
    on_plan: Callable[[BuildPlan], None] | None = None,
    on_done: Callable[[Unit], None] | None = None,
) -> BuildResult:
    """Plan and (unless ``dry_run``) run a build; config errors raise before any work."""
    started = time.time()
    stages = stages_until(until)
    pipe = load_pipeline(pipeline)
    man = read_manifest(manifest)
    store = Store(store_root)
    if dry_run:
        plan = plan_build(man, pipe, store, stages, DigestCache(store.read_cache("file-digests")))
        if on_plan:
            on_plan(plan)
        return BuildResult(plan, None, {})
    with store.lock(wait_s):
        cache = DigestCache(store.read_cache("file-digests"))
        plan = plan_build(man, pipe, store, stages, cache)
        if cache.dirty:
            store.write_cache("file-digests", cache.entries)
        if on_plan:
            on_plan(plan)
        execute(plan, store, workers, on_done)
        tables = write_tables(plan, store)
        record = build_record(plan, store, started, until)
        store.write_build_record(record)
    return BuildResult(plan, record, tables)


def store_status(store: Store) -> dict:
    """Per stage: what the last build planned, what is present now, what failed."""
    records = store.build_records()
    last = store.read_json(records[-1]) if records else None
    out = {"builds": len(records), "last": None, "stages": {}, "tables": {}, "objects": {}}
    for ref in store.iter_objects():
        out["objects"][ref.stage] = out["objects"].get(ref.stage, 0) + 1
    for name in store.table_names():
        t = store.read_table(name)
        out["tables"][name] = t.num_rows if isinstance(t, pa.Table) else 0
    if last:
        out["last"] = {"started": last["started"], "ok": last["ok"], "manifest": last["manifest"], "pipeline": last["pipeline"]["source"]}
        for stage, s in last["stages"].items():
            keys = [e["key"] for e in s["reused"] + s["built"]]
            present = sum(1 for k in keys if store.has(stage, k))
            out["stages"][stage] = {
                "planned": s["planned"],
                "built": present,
                "missing": len(keys) - present,
                "failed": len(s["failed"]),
                "failures": s["failed"],
            }
    return out


def verify(store: Store) -> list[str]:
    """Problems found: objects whose content no longer matches their digest,
    and manifest rows that point at missing objects. Empty when clean."""
    problems = []
    for ref in store.iter_objects():
        why = store.verify_object(ref)
        if why:
            problems.append(f"object {ref.stage}/{ref.key}: {why}")
    for name in store.table_names():
        t = store.read_table(name)
        if t is None or "key" not in t.column_names:
            continue
        stage = _table_stage(name)
        for k in sorted(set(t.column("key").to_pylist())):
            if not store.has(stage, k):
                problems.append(f"table {name}: rows point at missing object {stage}/{k}")
    return problems


def gc(store: Store, dry_run: bool = False, wait_s: float = 0.0, force: bool = False) -> dict[str, list[str]]:
    """Remove objects that neither a manifest nor the last build record
    references, and leftover temporaries. A store with objects but no
    manifests is refused (a lost manifests/ folder must not empty the store)
    unless ``force``."""
    with store.lock(wait_s):
        referenced: set[tuple[str, str]] = set()
        names = store.table_names()
        for name in names:
            t = store.read_table(name)
            if t is not None and "key" in t.column_names:
                stage = _table_stage(name)
                referenced.update((stage, k) for k in t.column("key").to_pylist())
        records = store.build_records()
        if records:
            for stage, s in store.read_json(records[-1])["stages"].items():
                referenced.update((stage, e["key"]) for e in s["reused"] + s["built"])
        if not names and not force and any(True for _ in store.iter_objects()):
            raise StoreError(f"Store {store.root} has objects but no manifests; refusing to collect everything (pass --force).")
        removed = {"objects": [], "temporaries": []}
        for ref in list(store.iter_objects()):
            if (ref.stage, ref.key) not in referenced:
                removed["objects"].append(f"{ref.stage}/{ref.key}")
                if not dry_run:
                    store.remove(store.object_path(ref.stage, ref.key))
        for path in list(store.iter_temporaries()):
            removed["temporaries"].append(path)
            if not dry_run:
                store.remove(path)
    return removed


def _table_stage(table: str) -> str:
    for mod in STAGES:
        if table in mod.TABLES:
            return mod.NAME
    return table
