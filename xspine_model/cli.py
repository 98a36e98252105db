"""``xspine-model``: the policy side. ``info`` summarises what a store offers for training."""

from __future__ import annotations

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


def main() -> None:
    app()
