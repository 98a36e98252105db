"""``xspine-model``: the policy side. ``info`` summarises what a store offers for training."""

from __future__ import annotations

import os

import typer

app = typer.Typer(add_completion=False, help="Train, roll out and grade policies on xspine stores.")


@app.callback()
def _root() -> None:
    """xspine-model commands."""


@app.command()
def info(store: str = typer.Option("xspine-store", "--store", "-s", help="Store root.")):
    """Vertebrae per dataset and level in a store (what the policy can be trained on)."""
    from xspine_data.anatomy.levels import PROCEDURE_LEVELS
    from xspine_data.store import Store

    from xspine_data.errors import XspineError

    try:
        table = Store(store).read_table("vertebrae")
    except XspineError as e:
        typer.secho(f"error: {e}", fg="red", err=True)
        raise typer.Exit(1)
    if table is None:
        typer.secho(f"error: store {store} has no vertebrae table; run xspine-data build first", fg="red", err=True)
        raise typer.Exit(1)
    df = table.to_pandas()
    counts = df.groupby(["dataset", "level"], observed=True).size().unstack(fill_value=0)
    counts = counts[[lv for lv in PROCEDURE_LEVELS if lv in counts.columns]]  # cranial to caudal
    typer.echo(counts.to_string())
    typer.echo(f"{df['subject'].nunique()} subjects, {len(df)} vertebrae")


@app.command()
def train(
    store: str = typer.Option(..., "--store", "-s", help="Store with built episodes and splits."),
    out: str = typer.Option(..., "--out", "-o", help="Run folder (config, logs, checkpoints, loss plot)."),
    config: str = typer.Option(None, "--config", "-c", help="ACT config TOML (pipelines/act-tiny.toml, pipelines/act-paper.toml; default: the study's sizes)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from RUN/checkpoints (last.safetensors + state.pt)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
):
    """Train ACT on the store's train split, validating on val each epoch."""
    from xspine_data.errors import XspineError

    from .config import load_config
    from .train import train as run_training

    try:
        cfg = load_config(config)
        summary = run_training(store, out, cfg, resume=resume, progress=progress)
    except (XspineError, KeyError) as e:
        typer.secho(f"error: {str(e).strip(chr(39))}", fg="red", err=True)
        raise typer.Exit(1)
    if os.environ.get("RANK", "0") != "0":
        return  # under torchrun only rank 0 reports
    typer.echo(
        f"trained {summary['parameters']:,} parameters for {summary['epoch'] + 1} epochs ({summary['step']} steps): "
        f"train L1 {summary['train_l1']:.4f}, val loss {summary['val_loss']:.4f} (best {summary['best_val_loss']:.4f}); run {out}"
    )


def main() -> None:
    app()


if __name__ == "__main__":  # torchrun -m xspine_model.cli train ...
    main()
