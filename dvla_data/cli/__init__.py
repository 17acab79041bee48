"""`dvla-data`: a thin command line over the library's stages; one module per command group."""

from __future__ import annotations

import typer

from dvla_data.cli import annotate, fit_fast, ingest, regenerate, run, subgoals

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Build LeRobot datasets for multimodal chain-of-thought VLA policies.")
for command_module in (regenerate, subgoals, annotate, fit_fast, ingest, run):
    command_module.register(app)


def main() -> None:
    app()

