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
from dataclasses import dataclass, field

import pyarrow as pa

from . import __version__, atlas
from .anatomy.levels import ALL_LEVELS
from .config import Pipeline, load_pipeline
from .errors import ConfigError, InputError, StoreError, XspineError
from .executor import Executor, check_scheduler, executors
from .manifest import Manifest, SubjectInput, read_manifest
from .stages import episodes as episodes_stage
from .stages import import_ct
from .stages import plan as plan_stage
from .stages import splits as splits_stage
from .stages import ssm as ssm_stage
from .store import Store
from .store.hashing import DigestCache, canonical_json, sha256_text
from .store.objects import GRACE_S
from .store.tables import SCHEMAS, to_table

#: Stages in dependency order. Each module has NAME, VERSION, TABLES, key_for and
#: run(payload, params, inputs, key, store).
STAGES = (import_ct, ssm_stage, plan_stage, episodes_stage, splits_stage)
STAGE_NAMES = tuple(s.NAME for s in STAGES)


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
    payload: SubjectInput | str | None = None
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
    manifest: Manifest
    pipeline: Pipeline
    stages: tuple[str, ...]
    units: list[Unit]
    #: stage -> subjects whose units of that stage wait on an earlier stage still to build (dry runs)
    pending: dict[str, int] = field(default_factory=dict)

    def count(self, stage: str, status: str) -> int:
        return sum(1 for u in self.units if u.stage == stage and u.status == status)

    def of(self, stage: str) -> list[Unit]:
        return [u for u in self.units if u.stage == stage]


def stage_params(pipeline: Pipeline, stage: str):
    return {
        "import": pipeline.import_,
        "ssm": pipeline.ssm,
        "plan": pipeline.plan,
        "episodes": pipeline.episode_stage,
        "splits": pipeline.splits,
    }[stage]


def stages_until(until: str | None) -> tuple[str, ...]:
    if until is None:
        return STAGE_NAMES
    if until not in STAGE_NAMES:
        raise ConfigError(f"Expected --until to name a stage in {list(STAGE_NAMES)}. Got {until!r} instead.")
    return STAGE_NAMES[: STAGE_NAMES.index(until) + 1]


def _cached(u: Unit, store: Store) -> None:
    """Mark ``u`` cached if its object exists (reading its rows), else leave it to build."""
    if not store.has(u.stage, u.key):
        return
    try:
        u.rows = store.read_meta(u.stage, u.key)["rows"]
        u.status = "cached"
    except Exception as e:  # damaged metadata: the object cannot be rewritten, only removed
        u.status, u.file = "failed", store.object_path(u.stage, u.key)
        u.error = f"cached object is damaged ({type(e).__name__}); run xspine-data verify, delete it, rebuild"


def _plan_import(plan: BuildPlan, store: Store, cache: DigestCache) -> None:
    for err in plan.manifest.errors:
        plan.units.append(Unit("import", err.subject or "?", status="failed", error=err.cause, file=err.file))
    params = plan.pipeline.import_
    for s in sorted(plan.manifest.subjects, key=lambda s: s.subject):
        u = Unit("import", s.subject, payload=s)
        plan.units.append(u)
        try:
            u.inputs = import_ct.unit_inputs(s, cache)
        except InputError as e:
            u.status, u.error, u.file = "failed", e.cause, e.file
            continue
        u.key = import_ct.key_for(params, u.inputs)
        _cached(u, store)


def _imported_levels(plan: BuildPlan) -> list[tuple[Unit, list[str]]]:
    """Import units with known outputs and the vertebra levels they hold; counts the others as pending."""
    out, waiting = [], 0
    for u in plan.of("import"):
        if u.rows is not None:
            out.append((u, [r["level"] for r in u.rows["vertebrae"]]))
        elif u.status == "build":
            waiting += 1
    for stage in ("ssm", "plan", "episodes"):
        if waiting and stage in plan.stages:
            plan.pending[stage] = waiting
    return out


def _plan_ssm(plan: BuildPlan, store: Store, cache: DigestCache) -> None:
    params = plan.pipeline.ssm
    covered = atlas.atlas_levels(params)
    wanted = {lv for _, lvs in _imported_levels(plan) for lv in lvs if lv in covered}
    for lv in sorted(wanted, key=ALL_LEVELS.index):
        u = Unit("ssm", level=lv, payload=lv, inputs=atlas.inputs_for(params, plan.pipeline.import_, lv, cache))
        u.key = ssm_stage.key_for(params, u.inputs)
        _cached(u, store)
        plan.units.append(u)


def _plan_plan(plan: BuildPlan, store: Store, cache: DigestCache) -> None:
    params = plan.pipeline.plan
    models = {u.level: u for u in plan.of("ssm")}
    for imp, levels in _imported_levels(plan):
        for lv in levels:
            u = Unit("plan", imp.subject, lv, payload=imp.payload)
            plan.units.append(u)
            model = models.get(lv)
            u.inputs = {"subject": imp.subject, "level": lv, "import": imp.key, "ssm": model.key if model else ""}
            if model is None:
                u.status = "skipped"
                u.rows = {
                    "trajectories": plan_stage.rejected_rows(
                        imp.payload, lv, u.inputs, "", f"no atlas members for level {lv}"
                    )
                }
                continue
            if model.status == "failed":
                u.status, u.error = "failed", f"the shape model of {lv} failed to build: {model.error}"
                # rejected rows stand in for the pedicles unless an earlier build's rows are kept
                u.rows = {"trajectories": plan_stage.rejected_rows(imp.payload, lv, u.inputs, "", u.error)}
                continue
            u.key = plan_stage.key_for(params, u.inputs)
            _cached(u, store)


def _plan_episodes(plan: BuildPlan, store: Store, cache: DigestCache) -> None:
    params = plan.pipeline.episode_stage
    waiting = 0
    for pu in plan.of("plan"):
        if pu.rows is None or pu.status == "failed":
            waiting += pu.status == "build"
            continue
        sides = {
            r["side"]: {k: r[k] for k in ("key", "import_key", "reason", "direction")} for r in pu.rows["trajectories"]
        }
        for row in pu.rows["trajectories"]:
            if not row["accepted"]:
                continue
            payload = {
                k: row[k] for k in ("subject", "level", "side", "trajectory", "entry_mm", "target_mm", "direction")
            }
            payload["dataset"] = pu.payload.dataset if isinstance(pu.payload, SubjectInput) else row["dataset"]
            payload["sides"] = sides  # both pedicles' axes aim the views
            for r in range(params.episodes.repeats):
                u = Unit("episodes", pu.subject, pu.level, f"{row['side']}/{r}", payload=payload)
                u.inputs = {"trajectory": row["trajectory"], "plan": pu.key, "import": row["import_key"], "repeat": r}
                u.key = episodes_stage.key_for(params, u.inputs)
                _cached(u, store)
                plan.units.append(u)
    if waiting:
        plan.pending["episodes"] = plan.pending.get("episodes", 0) + waiting


def _plan_splits(plan: BuildPlan, store: Store, cache: DigestCache) -> None:
    """No units: splits are assigned to the rows when the tables are written."""


_PLANNERS = {
    "import": _plan_import,
    "ssm": _plan_ssm,
    "plan": _plan_plan,
    "episodes": _plan_episodes,
    "splits": _plan_splits,
}


def plan_stage_units(plan: BuildPlan, stage: str, store: Store, cache: DigestCache) -> None:
    """Add the units of ``stage`` (with keys and cache status) to ``plan``."""
    _PLANNERS[stage](plan, store, cache)


def plan_build(
    manifest: Manifest, pipeline: Pipeline, store: Store, stages: tuple[str, ...], cache: DigestCache
) -> BuildPlan:
    """Keys and cache status of every unit that can be known without building
    (a dry run): later stages see only the outputs of units already cached."""
    plan = BuildPlan(manifest, pipeline, stages, [])
    for stage in stages:
        plan_stage_units(plan, stage, store, cache)
    return plan


def _code(stage: str) -> tuple[str, str]:
    """What a unit's key assumes of the code that builds it."""
    return __version__, STAGES[STAGE_NAMES.index(stage)].VERSION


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
        mod = STAGES[STAGE_NAMES.index(stage)]
        return {"rows": mod.run(payload, params, inputs, key, store)}
    except InputError as e:
        return {"error": e.cause, "file": e.file}
    except XspineError as e:
        return {"error": str(e)}
    except MemoryError:
        return {"error": "out of memory"}
    except Exception as e:  # a bug or an unforeseen input: record it, keep building the others
        first_line = str(e).splitlines()[0] if str(e) else ""
        file = payload.ct if isinstance(payload, SubjectInput) and stage == "import" else None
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
    root = store.base if store.local else store.root  # absolute: workers need not share the driver's cwd
    tasks = [
        (u.stage, u.payload, stage_params(plan.pipeline, u.stage), u.inputs, u.key, root, _code(u.stage)) for u in todo
    ]
    executor = executor(len(tasks))
    for i, out in executor.map_unordered(_run_unit, tasks, groups=[u.subject or u.name for u in todo]):
        u = todo[i]
        u.seconds = out.get("seconds", 0.0)
        if "rows" in out:
            u.status, u.rows = "built", out["rows"]
        else:
            u.status, u.error, u.file, u.traceback = "failed", out["error"], out.get("file"), out.get("traceback")
            if u.stage == "plan":  # every pedicle gets a row: a stand-in naming the failure, unless older rows survive
                u.rows = {
                    "trajectories": plan_stage.rejected_rows(
                        u.payload, u.level, u.inputs, "", f"planning failed: {u.error}"
                    )
                }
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
    tables, all_rows = {}, {}
    for stage in plan.stages:
        mod = STAGES[STAGE_NAMES.index(stage)]
        if mod is splits_stage:
            continue
        for table in mod.TABLES:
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
    for table, rows in all_rows.items():
        if "split" in SCHEMAS[table].names:
            for r in rows:
                r["split"] = ""  # unassigned unless the splits stage runs
    if "splits" in plan.stages:
        subjects = [(s.subject, s.dataset) for s in plan.manifest.subjects]
        all_rows["splits"] = splits_stage.assign(all_rows, subjects, plan.pipeline.splits)
    for table, rows in all_rows.items():
        tables[table] = to_table(table, rows)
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


def build_record(plan: BuildPlan, store: Store, started: float, until: str | None) -> dict:
    stages = {}
    for stage in plan.stages:
        us = plan.of(stage)
        stages[stage] = {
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
        "stages": stages,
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
    is called once a stage is planned."""
    started = time.time()
    stages = stages_until(until)
    pipe = load_pipeline(pipeline)
    man = read_manifest(manifest)
    if "ssm" in stages and not pipe.ssm.is_phantom:
        atlas.read_atlas_csv(pipe.ssm.atlas)  # a broken atlas stops the build before any work
    check_scheduler(scheduler, workers)
    store = Store(store_root)
    if dry_run:
        plan = BuildPlan(man, pipe, stages, [])
        cache = DigestCache(store.read_cache("file-digests"))
        for stage in stages:
            plan_stage_units(plan, stage, store, cache)
            if on_plan:
                on_plan(plan, stage)
        return BuildResult(plan, None, {})
    with store.lock(wait_s), executors(workers, scheduler) as executor:
        cache = DigestCache(store.read_cache("file-digests"))
        plan = BuildPlan(man, pipe, stages, [])
        for stage in stages:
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
        out["last"] = {
            "started": last["started"],
            "ok": last["ok"],
            "manifest": last["manifest"],
            "pipeline": last["pipeline"]["source"],
        }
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
                stage = _table_stage(name)
                referenced.update((stage, k) for k in t.column("key").to_pylist())
        records = store.build_records()
        if records:
            for stage, s in store.read_json(records[-1])["stages"].items():
                referenced.update((stage, e["key"]) for e in s["reused"] + s["built"])
        if not names and not force and any(True for _ in store.iter_objects()):
            raise StoreError(
                f"Store {store.root} has objects but no manifests; refusing to collect everything (pass --force)."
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


def _table_stage(table: str) -> str:
    for mod in STAGES:
        if table in mod.TABLES:
            return mod.NAME
    return table
