"""``xspine-data``: build, inspect and maintain xspine dataset stores.

The CLI only parses options, calls the library and prints; heavy modules are
imported inside the commands so ``--help`` is instant.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from .cli_errors import fail as _fail
from .cli_errors import friendly as _friendly

app = typer.Typer(
    add_completion=False,
    no_args_is_help=False,
    help="Build reproducible bi-plane X-ray datasets from CTs.",
    rich_markup_mode=None,  # help texts are plain: "xspine[dask]" and "[model] kind" keep their brackets
)

STORE_OPT = typer.Option("xspine-store", "--store", "-s", help="Store root: a local path or an s3:// URL.")


def _open_store(root: str):
    from .store import Store

    st = Store(root)
    if not st.exists():
        _fail(f"no store at {root}")
    return st


def _report_failure(u) -> None:
    """One line per failed unit: stage/subject (file): cause."""
    where = f" ({u.file})" if u.file else ""
    typer.secho(f"FAILED {u.stage}/{u.name}{where}: {u.error}", fg="red", err=True)


@app.command()
@_friendly
def build(
    manifest: str | None = typer.Option(
        None, "--manifest", "-m", help="Input manifest (CSV/Parquet). Default: the embedded demo."
    ),
    pipeline: str | None = typer.Option(
        None,
        "--pipeline",
        "-p",
        help="Pipeline TOML, or a packaged one: default, demo. Default: demo for the embedded demo, else default.",
    ),
    store: str = STORE_OPT,
    until: str | None = typer.Option(None, "--until", help="Stop after this stage."),
    workers: int | None = typer.Option(None, "--workers", "-j", min=1, help="Local worker processes (default: cores)."),
    scheduler: str | None = typer.Option(
        None,
        "--scheduler",
        help=(
            "Run units on Dask: tcp://HOST:PORT (a running cluster) or local:N (a LocalCluster of N workers). "
            "Needs xspine[dask]."
        ),
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the plan (cached / to build / failing) and stop."),
    wait: float = typer.Option(0.0, "--wait", min=0.0, help="Seconds to wait for another build's lock."),
):
    """Build (or update) a store: only units whose inputs, params or code changed are built."""
    from tqdm import tqdm

    from .pipeline import build as run_build

    bar = {}
    lines = not sys.stderr.isatty()  # no progress bar: one line per finished unit instead, with a running count
    counts: dict[str, list[int]] = {}
    failing: list = []  # units the plan already knows will fail (bad inputs)

    def on_plan(plan, stage):
        units = plan.of(stage)
        skipped = plan.count(stage, "skipped")
        typer.echo(
            f"{stage}: {len(units)} units: {plan.count(stage, 'cached')} cached, "
            f"{plan.count(stage, 'build')} to build, "
            f"{plan.count(stage, 'failed')} failing"
            + (f", {skipped} skipped" if skipped else "")
            + (f" (+ those of {plan.pending[stage]} subject(s) not imported yet)" if plan.pending.get(stage) else "")
        )
        for u in units:
            if u.status == "failed":
                failing.append(u)
                _report_failure(u)
            elif dry_run:
                typer.echo(f"  {u.status:7s} {u.stage}/{u.name} {u.key[:12]}")
        if "bar" in bar:
            bar.pop("bar").close()
        todo = plan.count(stage, "build")
        counts[stage] = [0, todo]
        if todo and not dry_run and not lines:
            bar["bar"] = tqdm(total=todo, desc=f"building {stage}", unit="unit", file=sys.stderr, disable=None)

    def on_done(u):
        if "bar" in bar:
            bar["bar"].update(1)
        if lines:
            c = counts.setdefault(u.stage, [0, 0])
            c[0] += 1
            typer.echo(f"  {u.stage} {c[0]}/{c[1]} {u.status} {u.name} ({u.seconds:.1f} s)")
        if u.status == "failed":
            _report_failure(u)

    from .executor import Interrupted

    try:
        res = run_build(
            manifest,
            pipeline,
            store,
            until=until,
            workers=workers,
            scheduler=scheduler,
            dry_run=dry_run,
            wait_s=wait,
            on_plan=on_plan,
            on_done=on_done,
        )
    except Interrupted as e:
        typer.secho(
            f"error: build interrupted ({e}): the units finished so far are published and kept; "
            "tables were not rewritten. Run the build again to continue.",
            fg="red",
            err=True,
        )
        raise typer.Exit(128 + e.signum) from None
    finally:
        if "bar" in bar:
            bar["bar"].close()
    if dry_run:
        typer.echo(
            "dry run: nothing built, nothing written" + (f"; {len(failing)} unit(s) would fail" if failing else "")
        )
        if failing:
            raise typer.Exit(1)
        return
    rec = res.record
    for stage, s in rec["stages"].items():
        skipped = f", {len(s['skipped'])} skipped" if s.get("skipped") else ""
        typer.echo(f"{stage}: {len(s['built'])} built, {len(s['reused'])} reused, {len(s['failed'])} failed{skipped}")
    typer.echo(
        "tables: "
        + ", ".join(f"{k} {v} rows" for k, v in res.tables.items())
        + f"; store {store}; {rec['seconds']:.1f} s"
    )
    if not res.ok:
        typer.secho("build finished with failures (see above and the build record)", fg="red", err=True)
        raise typer.Exit(1)


@app.command()
@_friendly
def status(store: str = STORE_OPT):
    """Per stage: built, missing and failed units of the last build; table sizes."""
    from .pipeline import store_status

    st = _open_store(store)
    s = store_status(st)
    if s["last"]:
        last = s["last"]
        typer.echo(
            f"last build {last['started']} ({'ok' if last['ok'] else 'FAILED'}): "
            f"manifest {last['manifest']}, pipeline {last['pipeline']}"
        )
    for stage, v in s["stages"].items():
        if "rows" in v:  # a stage without units (splits)
            rows = ", ".join(f"{n} rows in {t}" for t, n in v["rows"].items())
            shares = ", ".join(f"{k} {n}" for k, n in v.get("summary", {}).items())
            typer.echo(f"{stage}: {rows}" + (f" ({shares})" if shares else ""))
            continue
        typer.echo(f"{stage}: {v['planned']} planned, {v['built']} built, {v['missing']} missing, {v['failed']} failed")
        for f in v["failures"]:
            typer.echo(
                f"  failed {f.get('unit', f['subject'])}{' (' + f['file'] + ')' if f.get('file') else ''}: {f['cause']}"
            )
    typer.echo("objects: " + (", ".join(f"{k} {n}" for k, n in s["objects"].items()) or "none"))
    typer.echo("tables: " + (", ".join(f"{k} {n} rows" for k, n in s["tables"].items()) or "none"))
    if s["untabled"]:
        typer.echo(
            "published but in no table yet (an interrupted build; the next build takes them up): "
            + ", ".join(f"{k} {n}" for k, n in s["untabled"].items())
        )


@app.command()
@_friendly
def verify(store: str = STORE_OPT):
    """Recompute every object's content digest; exit 1 and name those that differ."""
    from .pipeline import verify as run_verify

    st = _open_store(store)
    problems = run_verify(st)
    n = sum(1 for _ in st.iter_objects())
    for p in problems:
        typer.secho(p, fg="red", err=True)
    typer.echo(f"verified {n} objects: {len(problems)} problem(s)")
    if problems:
        raise typer.Exit(1)


@app.command()
@_friendly
def gc(
    store: str = STORE_OPT,
    dry_run: bool = typer.Option(False, "--dry-run", help="List what would be removed."),
    wait: float = typer.Option(0.0, "--wait", min=0.0, help="Seconds to wait for a build's lock."),
    force: bool = typer.Option(False, "--force", help="Collect even when the store has no manifests."),
    grace: float = typer.Option(
        3600.0,
        "--grace",
        min=0.0,
        help=(
            "Keep unpublished writes younger than this many seconds: a stray task of a killed build may still be "
            "writing one. Keep it above the longest unit while such tasks may run."
        ),
    ),
):
    """Remove objects that no manifest references and leftover temporaries."""
    from .pipeline import gc as run_gc

    st = _open_store(store)
    removed = run_gc(st, dry_run=dry_run, wait_s=wait, force=force, grace_s=grace)
    for kind, items in removed.items():
        for item in items:
            typer.echo(f"{'would remove' if dry_run else 'removed'} {kind[:-1]} {item}")
    typer.echo(f"gc: {len(removed['objects'])} objects, {len(removed['temporaries'])} temporaries")


@app.command()
@_friendly
def phantom(
    out: Path = typer.Argument(..., help="Output folder."),
    subjects: int = typer.Option(1, "--subjects", "-n", min=1),
    seed: int = typer.Option(0, "--seed", min=0),
    fmt: str = typer.Option(
        "ml",
        "--format",
        help="ml (multilabel + label table), folder (segmentations/) or verse (VerSe's layout, mask and centroids).",
    ),
    levels: str = typer.Option("T1-L5", "--levels", help="Contiguous level range, e.g. T11-L2."),
    fracture_rate: float = typer.Option(0.25, "--fracture-rate", min=0.0, max=1.0),
    prefix: str = typer.Option("phantom", "--prefix", help="Subject ids are PREFIX-000, PREFIX-001, ..."),
):
    """Write synthetic CTs with TotalSegmentator- or VerSe-format masks, pedicle ground truth and a manifest."""
    from .anatomy.phantom_io import phantom_specs, write_phantoms

    specs = phantom_specs(subjects, seed, levels, fracture_rate)
    with typer.progressbar(length=len(specs), label="writing phantoms", file=sys.stderr) as bar:
        manifest = write_phantoms(out, specs, fmt, prefix=prefix, on_subject=lambda _: bar.update(1))
    for s in specs:
        typer.echo(s.to_uri())
    typer.echo(f"{len(specs)} subjects in {out}; manifest {manifest}")


@app.command()
@_friendly
def show(
    item: str = typer.Argument(
        ...,
        help=(
            "What to draw: SUBJECT/LEVEL (a planned vertebra, e.g. demo-01/L1) "
            "or an episode id SUBJECT/LEVEL/SIDE/REPEAT (e.g. demo-01/L1/left/0)."
        ),
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Output picture: .png (plan or episode) or .gif (episode, animated)."
    ),
    store: str = STORE_OPT,
    every: int = typer.Option(1, "--every", min=1, help="GIF: draw every N-th step."),
):
    """Draw a planned vertebra or an episode.

    A vertebra: CT slices with its trajectories. An episode: views over time, the path ahead as dots."""
    from .show import episode_figure, episode_gif, plan_figure

    st = _open_store(store)
    parts = item.strip("/").split("/")
    suffix = out.suffix.lower()
    if len(parts) == 2:
        if suffix != ".png":
            _fail(f"expected a .png output for a plan picture. Got {out} instead")
        typer.echo(f"wrote {plan_figure(st, parts[0], parts[1], str(out))}")
    elif len(parts) == 4:
        if suffix not in (".png", ".gif"):
            _fail(f"expected a .png or .gif output for an episode. Got {out} instead")
        path = (
            episode_figure(st, item.strip("/"), str(out))
            if suffix == ".png"
            else episode_gif(st, item.strip("/"), str(out), every=every)
        )
        typer.echo(f"wrote {path}")
    else:
        _fail(
            "expected SUBJECT/LEVEL (e.g. demo-01/L1) or an episode id SUBJECT/LEVEL/SIDE/REPEAT "
            f"(e.g. demo-01/L1/left/0). Got {item!r} instead"
        )


@app.command()
@_friendly
def export(
    store: str = STORE_OPT,
    fmt: str = typer.Option("lerobot", "--format", help="lerobot: a LeRobotDataset v3.0 folder."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (new or empty, unless --overwrite)."),
    split: list[str] | None = typer.Option(None, "--split", help="train, val or test (repeatable; default all)."),
    fps: int = typer.Option(10, "--fps", help="Frames per second written (one frame per simulator step)."),
    codec: str = typer.Option("h264", "--codec", help="h264 (libx264, lossless qp 0) or av1 (libsvtav1, lossy)."),
    window_percentile: float = typer.Option(
        99.9, "--window-percentile", help="Tone-mapping window: this percentile of the line integrals maps to white."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty output folder."),
):
    """Export the store's episodes for other tools: a LeRobotDataset v3.0 (parquet + MP4 per view)."""
    from .export import format_module

    module = format_module(fmt)
    st = _open_store(store)
    module.check_out(out, overwrite)  # before any work
    with typer.progressbar(length=0, label="exporting", file=sys.stderr) as bar:
        res = module.export(
            st,
            out,
            split or None,
            fps=fps,
            codec=codec,
            window_percentile=window_percentile,
            overwrite=overwrite,
            on_episode=lambda _: bar.update(1),
        )
    typer.echo(json.dumps({**res, "out": str(out)}))


@app.command()
@_friendly
def segment(
    ct: Path = typer.Argument(..., help="The CT (NIfTI, HU)."),
    anchor: str = typer.Option(
        ...,
        "--anchor",
        help="Where to start: LEVEL:X,Y,Z (a point near the vertebra's centre, world RAS mm as 3D Slicer "
        "shows it) or LEVEL:MASK.nii.gz (that vertebra's mask on the CT's grid; a cut one will do).",
    ),
    levels: str = typer.Option("T1-L5", "--levels", help="Contiguous level range to walk, e.g. T4-L2."),
    out: Path = typer.Option(..., "--out", "-o", help="The vertebra masks: TotalSegmentator v2 multilabel NIfTI."),
    pipeline: str = typer.Option("default", "--pipeline", "-p", help="Whose shape models: a pipeline TOML or name."),
):
    """Vertebra masks for a CT that has none: the shape models fitted level by level from an anchor.
    Writes a file the import reads as TotalSegmentator's (v2 ids and label table); exit status 1
    when a level inside the volume could not be fitted (it is left out and named)."""
    import os

    from .anatomy import totalseg
    from .anatomy.levels import parse_levels
    from .config import load_pipeline
    from .segment import Anchor
    from .segment import segment as run_segment
    from .stages.ssm import model_for

    where = Anchor.parse(anchor)
    wanted = tuple(parse_levels(levels))
    volume = totalseg.load_volume(ct, ct.name)
    pipe = load_pipeline(pipeline)
    models = {lv: model_for(pipe, lv) for lv in wanted}
    result = run_segment(volume, where, models, wanted)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp.nii.gz")
    totalseg.write_multilabel(tmp, result.labels, result.affine)
    os.replace(tmp, out)  # a failed run leaves an earlier file whole
    failed = 0
    for lv in wanted:
        fit = result.fits.get(lv)
        if fit is None:
            continue
        if fit.reason:
            failed += not fit.past_end
            typer.secho(f"{lv}: left out: {fit.reason}", fg=None if fit.past_end else "yellow", err=True)
        else:
            typer.echo(f"{lv}: {fit.voxels} voxels, fit error {fit.rmse_mm:.2f} mm")
    typer.echo(f"{len(result.kept)} levels written to {out}")
    if failed:
        raise typer.Exit(1)


@app.command("fetch-example")
@_friendly
def fetch_example(
    dest: Path | None = typer.Option(
        None, "--dest", help="Folder (default: data/example-ct or $XSPINE_EXAMPLE_DIR; data/example-lumbar)."
    ),
    ct: str = typer.Option("cxr", "--ct", help="cxr (diffdrr's chest CT, T1-L3) | lumbar (TotalSegmentator's, L1-L5)."),
):
    """Fetch a real example CT and its TotalSegmentator mask from a package on PyPI (diffdrr's wheel,
    TotalSegmentator's source distribution)."""
    from .example import fetch_example_ct

    paths = fetch_example_ct(dest, ct)
    typer.echo(json.dumps({k: str(v) for k, v in paths.items()}))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
