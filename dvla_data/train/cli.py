"""`dvla`: trainer and evaluator. Not built yet: each subcommand says so and exits with 3."""

from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Train and evaluate dVLA policies on dvla-data datasets (not yet built: every subcommand is a placeholder).")
NOT_YET = 3


def _not_yet(name: str) -> None:
    typer.echo(f"dvla {name}: not yet implemented (planned: issue 'dvla train and dvla eval')", err=True)
    raise typer.Exit(NOT_YET)


@app.command("fit-image-tokenizer")
def fit_image_tokenizer() -> None:
    """(not yet) Fit the image tokenizer on a dataset's frames."""
    _not_yet("fit-image-tokenizer")


@app.command()
def train() -> None:
    """(not yet) Train a discrete-diffusion policy."""
    _not_yet("train")


@app.command("eval")
def evaluate() -> None:
    """(not yet) Evaluate a trained policy."""
    _not_yet("eval")


def main() -> None:
    app()
