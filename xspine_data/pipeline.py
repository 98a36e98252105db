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
from collections.abc import Callable
from dataclasses import dataclass

import pyarrow as pa

from . import __version__, stages
from .anatomy.levels import ALL_LEVELS, planned_as
from .config import Pipeline, load_pipeline
from .errors import ConfigError, InputError, StoreError, XspineError, closest
from .executor import Executor, check_scheduler, executors, interruptible
from .manifest import Manifest, SubjectInput, read_manifest
from .stages.base import BuildPlan, Unit
from .store import Store
from .store.hashing import DigestCache, canonical_json, sha256_text
from .store.objects import GRACE_S
from .store.tables import to_table


def stage_params(pipeline: Pipeline, stage: str):
    return stages.get(stage).params(pipeline)


def stages_until(until: str | None) -> tuple[str, ...]:
    if until is None:
        return stages.NAMES
    if until not in stages.NAMES:
        raise ConfigError(
            f"Expected a stage in {list(stages.NAMES)} to build until. Got {until!r} instead."
            + closest(until, stages.NAMES),
            option="until",
        )
    return stages.NAMES[: stages.NAMES.index(until) + 1]


def plan_stage_units(plan: BuildPlan, stage: str, store: Store, cache: DigestCache) -> None:
    """Add the units of ``stage`` (with keys and cache status) to ``plan``."""
    stages.get(stage).plan_units(plan, store, cache)


def plan_build(
    manifest: Manifest, pipeline: Pipeline, store: Store, names: tuple[str, ...], cache: DigestCache
) -> BuildPlan:
    """Keys and cache status of every unit that can be known without building
    (a dry run): later stages see only the outputs of units already cached."""
    plan = BuildPlan(manifest, pipeline, names, [])
    for stage in names:
        plan_stage_units(plan, stage, store, cache)
    return plan


def _code(stage: str) -> tuple[str, str]:
    """What a unit's key assumes of the code that builds it."""
    return __version__, stages.get(stage).VERSION


def _run_unit(
    stage: str, payload, params, inputs: dict, key: str, store_root: str, code: tuple[str, str] | None = None
) -> dict:
    """Executor task: build one unit, return {"rows": ...} or {"error": ...} (never raises).

    ``code`` is the driver's (xspine version, stage version), which its key
    holds: a cluster worker running other code must not publish under it."""
    started = time.perf_counter()
    if code is not None and tuple(code) != _code(stage):
        return {
            "error": (
                f"worker runs xspine {__version__} ({stage} v{_code(stage)[1]}), "
                f"the driver {code[0]} ({stage} v{code[1]}): install the same code on both"
            ),
            "seconds": 0.0,
        }
    out = _run_stage(stage, payload, params, inputs, key, store_root)
    out["seconds"] = round(time.perf_counter() - started, 3)
    return out


def _run_stage(stage: str, payload, params, inputs: dict, key: str, store_root: str) -> dict:
    try:
        store = Store(store_root)
        return {"rows": stages.get(stage).run(payload, params, inputs, key, store)}
    except InputError as e:
        return {"error": e.cause, "file": e.file}
    except XspineError as e:
        return {"error": str(e)}
    except MemoryError:
        return {"error": "out of memory"}
    except Exception as e:  # a bug or an unforeseen input: record it, keep building the others
        first_line = str(e).splitlines()[0] if str(e) else ""
        blame = getattr(stages.get(stage), "input_file", None)  # the input an unforeseen failure blames
        file = blame(payload) if blame is not None else None
        return {
            "error": f"unexpected {type(e).__name__}: {first_line}",
            "file": file,
            "traceback": traceback.format_exc(),
        }


def execute(
    plan: BuildPlan,
    store: Store,
    executor: Callable[[int], Executor],
    on_done: Callable[[Unit], None] | None = None,
    stage: str | None = None,
) -> None:
    """Build the units of ``plan`` (of ``stage``, or all) that need it, in place;
    ``executor(n_tasks)`` gives where they run."""
    todo = [u for u in plan.units if u.status == "build" and (stage is None or u.stage == stage)]
    if not todo:
        return
    root = store.address  # absolute or a URL: workers need not share the driver's cwd
    tasks = [(u.stage, u.payload, plan.params_of(u.stage), u.inputs, u.key, root, _code(u.stage)) for u in todo]
    executor = executor(len(tasks))
    for i, out in executor.map_unordered(_run_unit, tasks, groups=[u.subject or u.name for u in todo]):
        u = todo[i]
        u.seconds = out.get("seconds", 0.0)
        if "rows" in out:
            u.status, u.rows = "built", out["rows"]
        else:
            u.status, u.error, u.file, u.traceback = "failed", out["error"], out.get("file"), out.get("traceback")
            failed_rows = getattr(stages.get(u.stage), "failed_rows", None)
            if failed_rows is not None:  # stand-in rows naming the failure, unless older rows survive
                u.rows = failed_rows(u)
        if on_done:
            on_done(u)


def _sort_key(r: dict):
    return (
        str(r.get("subject", "")),
        ALL_LEVELS.index(r["level"]) if "level" in r else -1,
        str(r.get("side", "")),
        r.get("repeat", -1),
    )


def write_tables(plan: BuildPlan, store: Store) -> dict[str, int]:
    """Rewrite each stage's manifests from the plan (sorted, deterministic).

    All tables are assembled before the first is written, and each carries
    the same ``xspine.generation`` (a digest of all their rows) in its
    metadata, so a reader can tell tables written together from a mix left
    by an interrupted write; unchanged content gives unchanged bytes."""
    failed = [(u.subject or None, u.level or None) for u in plan.units if u.status == "failed"]
    # stale rows only for what this build still covers: manifest subjects (or ones that failed) and levels
    keep = {s.subject for s in plan.manifest.subjects} | {u.subject for u in plan.units if u.status == "failed"} | {""}
    schemas = stages.schemas()
    all_rows: dict[str, list[dict]] = {}
    for stage in plan.stages:
        mod = stages.get(stage)
        if hasattr(mod, "fill"):  # its tables come from the others' rows, below
            continue
        for table in mod.SCHEMAS:
            rows = []
            for u in plan.of(stage):
                if u.rows is not None and u.status != "failed":
                    rows.extend(_decorate(r, u.payload) for r in u.rows[table])
            fresh = {_identity(r) for r in rows}
            rows.extend(
                r
                for r in _previous_rows(store, stage, table, failed)
                if _identity(r) not in fresh and r.get("subject", "") in keep
            )
            fresh = {_identity(r) for r in rows}
            for u in plan.of(stage):  # stand-in rows of failed units, where no earlier row survives
                if u.rows is not None and u.status == "failed":
                    rows.extend(_decorate(r, u.payload) for r in u.rows[table] if _identity(r) not in fresh)
            rows.sort(key=_sort_key)
            all_rows[table] = rows
    for mod in stages.STAGES:  # columns a later stage fills: unset unless it runs
        for column, default in getattr(mod, "FILLS", {}).items():
            for table, rows in all_rows.items():
                if column in schemas[table].names:
                    for r in rows:
                        r[column] = default
    for table, rows in all_rows.items():  # derived from the level alone: never cached, so old objects need no rebuild
        if "planned_as" in schemas[table].names:
            for r in rows:
                r["planned_as"] = planned_as(r["level"])
    for stage in plan.stages:
        mod = stages.get(stage)
        if hasattr(mod, "fill"):
            all_rows.update(mod.fill(all_rows, plan))
    tables = {table: to_table(schemas[table], rows) for table, rows in all_rows.items()}
    generation = sha256_text(canonical_json(all_rows)).encode()
    for name, t in tables.items():
        store.write_table(name, t.replace_schema_metadata({**t.schema.metadata, b"xspine.generation": generation}))
    return {name: t.num_rows for name, t in tables.items()}


def _identity(r: dict) -> tuple:
    """What a row describes: (subject, level, side, repeat), any of them absent."""
    return (r.get("subject", ""), r.get("level", ""), r.get("side", ""), r.get("repeat", -1))


def _decorate(row: dict, payload) -> dict:
    """Manifest-level columns (not part of the key) come from the current manifest."""
    row = dict(row, stale=False)
    if (
        isinstance(payload, dict) and "dataset" in payload
    ):  # episodes: the trajectory with the current manifest's dataset
        row["dataset"] = payload["dataset"]
    if isinstance(payload, SubjectInput):
        row["dataset"] = payload.dataset
        if "tags" in row:
            row["tags"] = payload.tags
    return row


def _previous_rows(store: Store, stage: str, table: str, failed: list[tuple[str | None, str | None]]) -> list[dict]:
    """Last good rows of the subjects / levels / vertebrae whose unit failed this time."""
    if not failed:
        return []
    old = store.read_table(table)
    if old is None:
        return []

    def hit(r: dict) -> bool:
        return any((s is None or s == r.get("subject")) and (lv is None or lv == r.get("level")) for s, lv in failed)

    return [dict(r, stale=True) for r in old.to_pylist() if hit(r) and r["key"] and store.has(stage, r["key"])]


def stage_record(plan: BuildPlan, stage: str) -> dict:
    """What a build did with a stage's units: planned, reused, built, skipped, failed (with causes)."""
    us = plan.of(stage)
    return {
        "planned": len(us),
        "reused": [_entry(u) for u in us if u.status == "cached"],
        "built": [{**_entry(u), "seconds": u.seconds} for u in us if u.status == "built"],
        "skipped": [
            {**_entry(u), "why": u.rows and next(iter(u.rows.values()))[0].get("reason", "")}
            for u in us
            if u.status == "skipped"
        ],
        "failed": [
            {
                **_entry(u),
                "file": u.file,
                "cause": u.error,
                "seconds": u.seconds,
                **({"traceback": u.traceback} if u.traceback else {}),
            }
            for u in us
            if u.status == "failed"
        ],
    }


def build_record(plan: BuildPlan, store: Store, started: float, until: str | None) -> dict:
    per_stage = {stage: stage_record(plan, stage) for stage in plan.stages}
    p = plan.pipeline
    params = {s: stage_params(p, s).to_dict() for s in plan.stages}
    return {
        "xspine_version": __version__,
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
        "seconds": round(time.time() - started, 3),
        "store": store.root,
        "manifest": plan.manifest.path,
        "pipeline": {
            "name": p.name,
            "source": p.source,
            "params": params,
            "digest": sha256_text(canonical_json(params)),
        },
        "until": until,
        "stages": per_stage,
        "ok": not any(u.status == "failed" for u in plan.units),
    }


def _entry(u: Unit) -> dict:
    return {"unit": u.name, "subject": u.subject, "level": u.level, "key": u.key}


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
    scheduler: str | None = None,
    dry_run: bool = False,
    wait_s: float = 0.0,
    on_plan: Callable[[BuildPlan, str], None] | None = None,
    on_done: Callable[[Unit], None] | None = None,
) -> BuildResult:
    """Plan and (unless ``dry_run``) run a build, stage by stage (a stage's
    units are known once the stage before it has run); config errors raise
    before any work. Units run on ``workers`` local processes, or on the Dask
    ``scheduler`` (``tcp://HOST:PORT`` or ``local:N``). ``on_plan(plan, stage)``
    is called once a stage is planned. Without ``pipeline``, the embedded demo (no ``manifest``) builds
    with the packaged demo pipeline and a manifest with the default (study quality)."""
    started = time.time()
    names = stages_until(until)
    if pipeline is None:  # the embedded demo builds fast with its own recipe; a user's manifest gets the default
        pipeline = "demo" if manifest is None else "default"
    pipe = load_pipeline(pipeline)
    man = read_manifest(manifest)
    for stage in names:  # a broken input outside the manifest (an atlas) stops the build before any work
        check = getattr(stages.get(stage), "check", None)
        if check is not None:
            check(pipe)
    check_scheduler(scheduler, workers)
    store = Store(store_root)
    if dry_run:
        plan = BuildPlan(man, pipe, names, [])
        cache = DigestCache(store.read_cache("file-digests"))
        for stage in names:
            plan_stage_units(plan, stage, store, cache)
            if on_plan:
                on_plan(plan, stage)
        return BuildResult(plan, None, {})
    with interruptible(), store.lock(wait_s), executors(workers, scheduler) as executor:
        cache = DigestCache(store.read_cache("file-digests"))
        plan = BuildPlan(man, pipe, names, [])
        for stage in names:
            plan_stage_units(plan, stage, store, cache)
            if cache.dirty:
                store.write_cache("file-digests", cache.entries)
                cache.dirty = False
            if on_plan:
                on_plan(plan, stage)
            execute(plan, store, executor, on_done, stage)
        tables = write_tables(plan, store)
        record = build_record(plan, store, started, until)
        store.write_build_record(record)
    return BuildResult(plan, record, tables)


def build_stage(
    store_root: str,
    name: str,
    params,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    wait_s: float = 0.0,
    on_plan: Callable[[BuildPlan, str], None] | None = None,
    on_done: Callable[[Unit], None] | None = None,
) -> BuildResult:
    """Build the plugin stage ``name`` (``stages.plugins()``) on a built store, with ``params``
    given by the caller (they are the stage's ``params_of``, and in its keys as ever).

    Its units are planned, cached or built and published as in ``build``, under the store's
    lock. Its tables are merged, not rewritten: rows of its other builds (other params, other
    inputs) stay, this build's rows replace those with the same key, and the table is sorted,
    so the same builds in any order give the same bytes. ``record`` holds the stage's entry
    of a build record (it is not added to the store's build records, which describe the
    manifest's builds)."""
    if name in stages.NAMES:
        raise ConfigError(f"Stage {name!r} is a pipeline stage: build it with xspine-data build.")
    mod = stages.get(name)
    store = Store(store_root)
    check_scheduler(scheduler, workers)
    with interruptible(), store.lock(wait_s), executors(workers, scheduler) as executor:
        plan = BuildPlan(None, None, (name,), [], params={name: params})
        mod.plan_units(plan, store, DigestCache(store.read_cache("file-digests")))
        if on_plan:
            on_plan(plan, name)
        execute(plan, store, executor, on_done, name)
        tables = {}
        for table, schema in mod.SCHEMAS.items():
            rows = [r for u in plan.of(name) if u.rows is not None and u.status != "failed" for r in u.rows[table]]
            keys = {r["key"] for r in rows}
            old = store.read_table(table)
            rows += [r for r in (old.to_pylist() if old is not None else []) if r["key"] not in keys]
            rows.sort(key=lambda r: (_sort_key(r), r["key"]))
            t = to_table(schema, rows)
            generation = sha256_text(canonical_json(rows)).encode()
            store.write_table(table, t.replace_schema_metadata({**t.schema.metadata, b"xspine.generation": generation}))
            tables[table] = t.num_rows
    record = {"stages": {name: stage_record(plan, name)}, "ok": not any(u.status == "failed" for u in plan.units)}
    return BuildResult(plan, record, tables)


def _in_stage_order(d: dict) -> dict:
    """``d`` (keyed by stage) in pipeline order; names no stage has last, sorted."""
    order = {name: i for i, name in enumerate(stages.NAMES)}
    return dict(sorted(d.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0])))


def store_status(store: Store) -> dict:
    """Per stage, in pipeline order: what the last build planned, what is present now, what failed;
    for a stage without units (splits), its tables' rows; and the published objects that no table
    names yet (left by an interrupted build: the next build takes them up)."""
    records = store.build_records()
    last = store.read_json(records[-1]) if records else None
    out = {"builds": len(records), "last": None, "stages": {}, "tables": {}, "objects": {}, "untabled": {}}
    tables = {name: store.read_table(name) for name in store.table_names()}
    in_tables: set[tuple[str, str]] = set()
    for name, t in tables.items():
        out["tables"][name] = t.num_rows if isinstance(t, pa.Table) else 0
        if isinstance(t, pa.Table) and "key" in t.column_names:
            in_tables.update((stages.stage_of_table(name), k) for k in t.column("key").to_pylist())
    for ref in store.iter_objects():
        out["objects"][ref.stage] = out["objects"].get(ref.stage, 0) + 1
        if (ref.stage, ref.key) not in in_tables:
            out["untabled"][ref.stage] = out["untabled"].get(ref.stage, 0) + 1
    out["objects"], out["untabled"] = _in_stage_order(out["objects"]), _in_stage_order(out["untabled"])
    if last:
        out["last"] = {
            "started": last["started"],
            "ok": last["ok"],
            "manifest": last["manifest"],
            "pipeline": last["pipeline"]["source"],
        }
        for stage, s in _in_stage_order(last["stages"]).items():
            keys = [e["key"] for e in s["reused"] + s["built"]]
            present = sum(1 for k in keys if store.has(stage, k))
            entry = {
                "planned": s["planned"],
                "built": present,
                "missing": len(keys) - present,
                "failed": len(s["failed"]),
                "failures": s["failed"],
            }
            mod = stages.get(stage) if stage in stages.NAMES else None
            if mod is not None and hasattr(mod, "fill"):  # no units: what it wrote
                entry["rows"] = {name: out["tables"].get(name, 0) for name in mod.SCHEMAS}
                if hasattr(mod, "summary"):
                    entry["summary"] = mod.summary({n: t for n, t in tables.items() if n in mod.SCHEMAS})
            out["stages"][stage] = entry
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
        stage = stages.stage_of_table(name)
        for k in sorted(set(t.column("key").to_pylist())):
            if k and not store.has(stage, k):  # "" = a row with no object (e.g. a level without atlas)
                problems.append(f"table {name}: rows point at missing object {stage}/{k}")
    return problems


def gc(
    store: Store, dry_run: bool = False, wait_s: float = 0.0, force: bool = False, grace_s: float = GRACE_S
) -> dict[str, list[str]]:
    """Remove objects that neither a manifest nor the last build record
    references, and leftover temporaries of interrupted writes older than
    ``grace_s`` (a stray task of a killed build may still be writing a
    younger one). A store with objects but no manifests is refused (a lost
    manifests/ folder must not empty the store) unless ``force``."""
    with store.lock(wait_s):
        referenced: set[tuple[str, str]] = set()
        names = store.table_names()
        for name in names:
            t = store.read_table(name)
            if t is not None and "key" in t.column_names:
                stage = stages.stage_of_table(name)
                referenced.update((stage, k) for k in t.column("key").to_pylist())
        records = store.build_records()
        if records:
            for stage, s in store.read_json(records[-1])["stages"].items():
                referenced.update((stage, e["key"]) for e in s["reused"] + s["built"])
        if not names and not force and any(True for _ in store.iter_objects()):
            raise StoreError(
                f"Store {store.root} has objects but no manifests; refusing to collect everything unless forced.",
                option="force",
            )
        removed = {"objects": [], "temporaries": []}
        for ref in list(store.iter_objects()):
            if (ref.stage, ref.key) not in referenced:
                removed["objects"].append(f"{ref.stage}/{ref.key}")
                if not dry_run:
                    store.remove(store.object_path(ref.stage, ref.key))
        for path in list(store.iter_temporaries(grace_s)):
            removed["temporaries"].append(path)
            if not dry_run:
                store.remove(path)
    return removed
