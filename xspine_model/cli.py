"""``xspine-model``: the policy side. ``info`` summarises what a store offers for training."""

from __future__ import annotations

import json
import os

import typer

from xspine_data.cli_errors import fail, friendly
from xspine_data.errors import ConfigError
from xspine_data.sim.dose import DETECTOR_UGY

app = typer.Typer(
    add_completion=False,
    help="Train, roll out and grade policies on xspine stores.",
    rich_markup_mode=None,  # help texts are plain: "[model] kind" keeps its brackets
)


@app.callback()
def _root() -> None:
    """xspine-model commands."""


@app.command()
@friendly
def info(store: str = typer.Option("xspine-store", "--store", "-s", help="Store root.")):
    """Vertebrae per dataset and level in a store (what the policy can be trained on)."""
    from xspine_data.anatomy.levels import SPINE_LEVELS
    from xspine_data.store import Store

    table = Store(store).read_table("vertebrae")
    if table is None:
        fail(f"store {store} has no vertebrae table; run xspine-data build first")
    df = table.to_pandas()
    counts = df.groupby(["dataset", "level"], observed=True).size().unstack(fill_value=0)
    counts = counts[[lv for lv in SPINE_LEVELS if lv in counts.columns]]  # cranial to caudal
    typer.echo(counts.to_string())
    typer.echo(f"{df['subject'].nunique()} subjects, {len(df)} vertebrae")


def _stop_rule(text: str) -> tuple[float, float, int]:
    """``--stop MM,DEG,K`` -> (stop_mm, stop_deg, stop_steps), refused in one line otherwise."""
    parts = text.split(",")
    try:
        mm, deg, k = float(parts[0]), float(parts[1]), int(parts[2])
        ok = len(parts) == 3 and mm >= 0 and deg >= 0 and k >= 0
    except (ValueError, IndexError):
        ok = False
    if not ok:
        raise ConfigError(
            f"Expected --stop MM,DEG,K (mm >= 0, deg >= 0, a whole K >= 0). Got {text!r} instead.", option="stop"
        )
    return mm, deg, k


@app.command()
@friendly
def train(
    store: str = typer.Option(..., "--store", "-s", help="Store with built episodes and splits."),
    out: str = typer.Option(..., "--out", "-o", help="Run folder (config, logs, checkpoints, loss plot)."),
    config: str = typer.Option(
        ...,
        "--config",
        "-c",
        help=(
            "Run config TOML; [model] kind picks the policy "
            "(pipelines/landmarks.toml, act.toml: the recipes; act-paper.toml: the study's ACT)."
        ),
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue from RUN/checkpoints (last.safetensors + state.pt)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
):
    """Train a policy (ACT or landmarks) on the store's train split, validating on val each epoch."""
    from xspine_data.threads import cap_threads

    from .config import load_config
    from .training.train import train as run_training

    cap_threads()
    cfg = load_config(config)
    summary = run_training(store, out, cfg, resume=resume, progress=progress)
    if os.environ.get("RANK", "0") != "0":
        return  # under torchrun only rank 0 reports
    typer.echo(
        f"trained {summary['parameters']:,} parameters for {summary['epoch'] + 1} epochs ({summary['step']} steps): "
        f"train loss {summary['train_loss']:.4f}, val loss {summary['val_loss']:.4f} "
        f"(best {summary['best_val_loss']:.4f}); run {out}"
    )


@app.command()
@friendly
def restat(
    run: str = typer.Argument(..., help="Run folder (trained on this store's train split)."),
    store: str = typer.Option(None, "--store", "-s", help="Store the run was trained on (default: its config's)."),
):
    """Recompute a run's train statistics (e.g. the landmark level prior) into its checkpoints; weights untouched."""
    from xspine_data.threads import cap_threads

    from .training.train import restat as run_restat

    cap_threads()
    stats = run_restat(run, store)
    typer.echo(f"{run}: statistics recomputed ({', '.join(sorted(stats))})")


@app.command()
@friendly
def corrections(
    run: str = typer.Argument(..., metavar="RUN", help="Run folder (its best checkpoint) or checkpoint file."),
    store: str = typer.Option(..., "--store", "-s", help="Store with built episodes and splits."),
    round_: int = typer.Option(1, "--round", min=0, help="The DAgger round these corrections are for."),
    beta: float = typer.Option(0.0, "--beta", help="Probability that a step executes the expert's action."),
    repeats: int = typer.Option(1, "--repeats", min=1, help="Rollouts per train trajectory."),
    seed: int = typer.Option(0, "--seed", help="Seeds the starts and view offsets."),
    workers: int = typer.Option(None, "--workers", "-j", min=1, help="Worker processes (default: the cores)."),
    shots: int = typer.Option(0, "--shots", min=0, help="Shot budget of each rollout, as eval's (0: unlimited)."),
):
    """Roll a policy out on the train subjects and store the expert's corrections (DAgger's data)."""
    from xspine_data.threads import cap_threads

    from .dagger.corrections import build

    cap_threads()
    res = build(store, run, workers=workers, round=round_, beta=beta, repeats=repeats, seed=seed, shots=shots)
    s = res.record["stages"]["corrections"]
    typer.echo(
        f"corrections: {s['planned']} rollouts, {len(s['built'])} built, {len(s['reused'])} reused, "
        f"{len(s['failed'])} failed; {res.tables.get('corrections', 0)} rows in the corrections table"
    )
    for f in s["failed"]:
        typer.echo(f"  failed {f['unit']}: {f['cause']}", err=True)
    if not res.ok:
        raise typer.Exit(1)


@app.command()
@friendly
def dagger(
    store: str = typer.Option(..., "--store", "-s", help="Store with built episodes and splits."),
    config: str = typer.Option(..., "--config", "-c", help="Run config TOML of the policy (e.g. landmarks.toml)."),
    out: str = typer.Option(..., "--out", "-o", help="DAgger run folder (a run folder per round, rounds.parquet)."),
    rounds: int = typer.Option(3, "--rounds", min=0, help="Correction rounds after round 0."),
    repeats: int = typer.Option(1, "--repeats", min=1, help="Correction rollouts per train trajectory and round."),
    beta: float = typer.Option(0.0, "--beta", help="Probability that a correction step executes the expert's action."),
    round_epochs: int = typer.Option(5, "--round-epochs", min=1, help="Epochs per round after round 0."),
    round_lr: float = typer.Option(0.0, "--round-lr", min=0.0, help="Their learning rate (0: the config's)."),
    warm: bool = typer.Option(True, "--warm/--cold", help="Start each round from the last one's weights."),
    eval_repeats: int = typer.Option(1, "--eval-repeats", min=1, help="Val rollouts per trajectory and round."),
    seed: int = typer.Option(0, "--seed", help="Seeds the corrections' starts and the val cases."),
    start: str = typer.Option("", "--start", help="A trained run or checkpoint to take as round 0."),
    round_keep: str = typer.Option("val", "--round-keep", help="A round's policy: val (lowest val loss) | last epoch."),
    workers: int = typer.Option(None, "--workers", "-j", min=1, help="Correction worker processes."),
    shots: int = typer.Option(
        0, "--shots", min=0, help="Shot budget of the corrections' rollouts and the val evals (0: unlimited)."
    ),
    progress: bool = typer.Option(False, "--progress/--no-progress", help="Show a progress bar."),
):
    """DAgger: train, roll out, correct, retrain on the union; resumable, each round graded on val."""
    from xspine_data.threads import cap_threads

    from .config import load_config
    from .dagger.rounds import DaggerSettings
    from .dagger.rounds import dagger as run_dagger

    cap_threads()
    settings = DaggerSettings(
        rounds, repeats, beta, round_epochs, round_lr, warm, eval_repeats, seed, start, round_keep, shots
    )
    rows = run_dagger(store, load_config(config), out, settings, workers=workers, progress=progress, log=typer.echo)
    for r in rows:
        typer.echo(
            f"round {r['round']}: val {r['val_acceptable_pct']:.1f} % acceptable, "
            f"{r['val_not_inserted_pct']:.1f} % not inserted ({r['corrections']} corrections)"
        )


@app.command("run-xray")
@friendly
def run_xray_cmd(
    run: str = typer.Argument(None, help="Run folder (its best checkpoint) or checkpoint file."),
    image: list[str] = typer.Option(
        ..., "--image", "-i", help="An X-ray: DICOM, or 16-bit PNG/TIFF (repeat: AP, LAT)."
    ),
    matrix: list[str] = typer.Option(..., "--matrix", "-m", help="Its projection-matrix JSON (one per --image)."),
    level: str = typer.Option(..., "--level", help="Target level, e.g. L1."),
    side: str = typer.Option(..., "--side", help="left | right (patient)."),
    out: str = typer.Option(..., "--out", "-o", help="Output folder: steps.parquet, poses.npy, result.json, overlays."),
    store: str = typer.Option(..., "--store", "-s", help="The store the policy was trained on (its [sim] settings)."),
    subject: str = typer.Option(None, "--subject", help="The subject's registered, planned CT in --store: grades."),
    centre: str = typer.Option(None, "--centre", help="X,Y,Z: the level's centre (mm, the matrices' frame)."),
    start_pose: str = typer.Option(None, "--start-pose", help="JSON 4 x 4 start pose (needed without --subject)."),
    log: str = typer.Option("intensity", "--log", help="intensity (p = ln(I0/I)) | none (pixels hold p x --scale)."),
    i0: float = typer.Option(None, "--i0", help="Open-beam intensity (default: the image's 99.9th percentile)."),
    scale: float = typer.Option(4096.0, "--scale", help="With --log none: pixel units per unit of p."),
    policy: str = typer.Option(None, "--policy", help="expert | noisy-expert:K (need --subject); default RUN's."),
    seed: int = typer.Option(0, "--seed", help="Seeds the start as eval does (with --subject)."),
    repeat: int = typer.Option(0, "--repeat", min=0, help="Which of eval's repeats' start to take."),
    max_steps: int = typer.Option(None, "--max-steps", min=1, help="Step budget (default 1.5 x the episodes' T)."),
    shots: int = typer.Option(
        None, "--shots", min=1, help="Shot budget (1 with --shot-mode checks: the study's two initial views)."
    ),
    shot_mode: str = typer.Option("every", "--shot-mode", help="every | checks (as eval's)."),
    gif: bool = typer.Option(True, "--gif/--no-gif", help="Write overlay.gif (every step)."),
):
    """Run a policy closed-loop on static calibrated X-rays, the cannula rendered in at every step."""
    from xspine_data.threads import cap_threads

    from .xray.run import run_xray

    cap_threads()
    xyz = None
    if centre is not None:
        try:
            xyz = tuple(float(v) for v in centre.split(","))
            assert len(xyz) == 3
        except (ValueError, AssertionError):
            raise ConfigError(f"Expected --centre X,Y,Z in mm. Got {centre!r} instead.", option="centre") from None
    res = run_xray(
        run,
        image,
        matrix,
        level,
        side,
        out,
        store=store,
        subject=subject,
        centre=xyz,
        start_pose=start_pose,
        log=log,
        i0=i0,
        scale=scale,
        seed=seed,
        repeat=repeat,
        max_steps=max_steps,
        policy_spec=policy,
        gif=gif,
        shots=shots,
        shot_mode=shot_mode,
    )
    typer.echo(json.dumps(res, default=float))


@app.command("eval")
@friendly
def eval_(
    run: str = typer.Argument(
        None, help="Run folder (its best checkpoint) or a checkpoint file; needed for --policy act."
    ),
    store: str = typer.Option(
        ..., "--store", "-s", help="Store with plans (and episodes: their imaging settings are used)."
    ),
    out: str = typer.Option(..., "--out", "-o", help="Evaluation table (.parquet), one row per rollout."),
    policy: str = typer.Option(
        None,
        "--policy",
        help=(
            "expert | noisy-expert:K (entry offset K mm) | a kind (act, landmarks; checked against RUN). "
            "Default: RUN's policy."
        ),
    ),
    split: str = typer.Option("test", "--split", help="train | val | test | all."),
    dataset: str = typer.Option(None, "--dataset", help="Only this dataset's subjects (e.g. an unseen fractured set)."),
    init: str = typer.Option(
        None, "--init", help="random | center (the study's ablation); default: what the store's episodes used."
    ),
    repeats: int = typer.Option(1, "--repeats", min=1, help="Rollouts per trajectory."),
    query_every: int = typer.Option(
        1, "--query-every", min=1, help="Query the policy every N steps (temporal ensembling in between)."
    ),
    m: float = typer.Option(
        None,
        "--ensemble-m",
        help=(
            "Temporal ensembling weight exp(-m i), i = 0 the oldest prediction. "
            "Default: the policy's own (ACT's [model] ensemble_m; 0.01 for the others)."
        ),
    ),
    lock_insertion: bool = typer.Option(
        False, "--lock-insertion", help="Freeze translation and rotation once insertion starts."
    ),
    stop: str = typer.Option(
        None,
        "--stop",
        help=(
            "MM,DEG,K: ACT's own stop in place of the run's [model] stop_mm, stop_deg, stop_steps "
            "(K standing insertion actions in a row; K = 0 never stops)."
        ),
    ),
    seed: int = typer.Option(0, "--seed", help="Seeds the cases (views, start), the same for every policy."),
    detector_ugy: float = typer.Option(
        DETECTOR_UGY,
        "--detector-ugy",
        min=1e-6,
        help="Dose of a noise-free store: the exposure control's detector air kerma a frame, uGy "
        "(0.05: pulsed fluoroscopy; docs/simulator.md, Dose).",
    ),
    shots: int = typer.Option(
        None,
        "--shots",
        min=1,
        help="Shot budget: bi-plane acquisitions a rollout may take; one more asked for ends it where it stands.",
    ),
    shot_mode: str = typer.Option(
        "every",
        "--shot-mode",
        help="every: a shot at every query | checks: only where the policy asks for one (landmarks: its start, "
        "phase ends and error bound; ACT: its start, its chunk's phase ends and the chunk's end; expert, "
        "noisy-expert: each phase's start).",
    ),
    limit: int = typer.Option(None, "--limit", help="At most this many trajectories."),
    max_steps: int = typer.Option(
        None, "--max-steps", min=0, help="Step budget per rollout (default 1.5 T; the expert uses T - 1)."
    ),
    replay: bool = typer.Option(
        False, "--replay", help="Roll out from each stored episode's own start and view offsets (what training saw)."
    ),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Continue an interrupted eval into the same --out (same settings): finished rollouts are kept.",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
):
    """Roll a policy out on a split's planned trajectories in the simulator and grade each rollout (Gertzbein-Robbins).

    The table is rewritten after every rollout, so an interrupted eval keeps what it finished."""
    import pandas as pd

    from xspine_data.threads import cap_threads

    from .evaluation.evaluate import evaluate

    params = {
        "policy": policy,
        "split": split,
        "dataset": dataset,
        "init": init,
        "repeats": repeats,
        "query_every": query_every,
        "ensemble_m": m,
        "lock_insertion": lock_insertion,
        "seed": seed,
        "run": run,
        "limit": limit,
        "max_steps": max_steps,
        "replay": replay,
        "detector_ugy": detector_ugy,
        "shots": shots,
        "shot_mode": shot_mode,
    }
    cap_threads()
    rows = evaluate(
        store,
        policy,
        split,
        init,
        run,
        seed,
        repeats,
        query_every,
        m,
        lock_insertion,
        limit,
        progress,
        dataset,
        max_steps=max_steps,
        replay=replay,
        out=out,
        resume=resume,
        params=params if stop is None else {**params, "stop": stop},  # tables before --stop resume as they were
        stop=None if stop is None else _stop_rule(stop),
        detector_ugy=detector_ugy,
        shots=shots,
        shot_mode=shot_mode,
    )
    df = pd.DataFrame(rows)
    dist = df.grade.value_counts(normalize=True).reindex(list("ABCDE"), fill_value=0.0)
    ok = df[df.inserted]
    typer.echo(
        f"{len(df)} rollouts ({df['policy'].iloc[0]}, {split}, {df['init'].iloc[0]}, "
        f"{df.steps.mean():.1f} of {df.max_steps.iloc[0]} steps): "
        f"acceptable {100 * df.acceptable.mean():.1f} % ("
        + ", ".join(f"{g} {100 * v:.1f}" for g, v in dist.items())
        + f"), complete {100 * df.complete.mean():.1f} %; "
        f"entry {ok.entry_mm.mean():.2f} +- {ok.entry_mm.std():.2f} mm, "
        f"angle {ok.angle_deg.mean():.2f} +- {ok.angle_deg.std():.2f} deg; "
        f"{df.shots.median():.0f} shots (median), DAP {1e3 * df.dap_gycm2.mean():.1f} mGy cm^2, "
        f"K_a,r {df.kar_mgy.mean():.2f} mGy a rollout (mean); wrote {out}"
    )


@app.command()
@friendly
def diagnose(
    run: str = typer.Argument(..., help="Run folder (its best checkpoint) or a checkpoint file."),
    store: str = typer.Option(..., "--store", "-s", help="Store with episodes and splits."),
    split: str = typer.Option("val", "--split", help="The held-out split to compare with train; all: every subject."),
    out: str = typer.Option(..., "--out", "-o", help="Folder for the Parquet tables and PNGs."),
    frames: int = typer.Option(200, "--frames", min=1, help="Random frames per split."),
    seed: int = typer.Option(0, "--seed", help="Seed of the frames drawn."),
    train_store: str = typer.Option(
        None,
        "--train-store",
        help="The store whose train split the run is compared with. Default: --store when it has one, "
        "else the store the run's config.json records (a store of held-out CTs has no train split).",
    ),
):
    """Open-loop errors of a trained policy on a split.

    Per action dimension and phase against predicting the mean; for the landmark policy, its pixel and 3-D errors."""
    from xspine_data.threads import cap_threads

    from .evaluation.diagnose import diagnose as run_diagnose
    from .evaluation.diagnose import summaries

    cap_threads()
    tables = run_diagnose(run, store, split, out, frames, seed, train_store)
    for name, df in summaries(tables).items():
        typer.echo(f"{name}:\n{df.round(3).to_string()}\n")
    typer.echo(f"wrote {out}")


@app.command()
@friendly
def report(
    evals: list[str] = typer.Argument(
        ..., help="Evaluation tables (.parquet) from xspine-model eval; several are compared side by side."
    ),
    out: str = typer.Option(..., "--out", "-o", help="Folder for report.md and the figures."),
):
    """The study's tables and figures from evaluation tables.

    Grade distribution, grades per level, entry / angle by level and side, ablation table."""
    from .evaluation.report import write_report

    missing = [e for e in evals if not os.path.exists(e)]
    if missing:
        fail(f"no such evaluation table: {', '.join(missing)}")
    typer.echo(f"wrote {write_report(list(evals), out)}")


def main() -> None:
    app()


if __name__ == "__main__":  # torchrun -m xspine_model.cli train ...
    main()
