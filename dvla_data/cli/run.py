"""`dvla-data run`: a whole pipeline from one config."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from dvla_data.cli._console import console, say


def run_pipeline(config: Path, out: Path | None = None, executor: str = "local", address: str | None = None,
                 workers: int | None = None, start_from: str | None = None) -> int:
    """Run a pipeline config with progress bars and a summary; returns the exit code."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from dvla_data import reports
    from dvla_data.pipeline import PipelineConfigError, PipelineRunner, load_pipeline

    try:
        pipeline = load_pipeline(config, out=out)
        runner = PipelineRunner(pipeline, executor=executor, address=address, workers=workers)
        if start_from:
            pipeline.stage(start_from)  # an unknown stage is a usage error, before any work
    except PipelineConfigError as err:
        say("error:", "red", str(err))
        return 2

    def announce(record) -> None:
        say(f"{record.id}:", "green" if record.status != "failed" else "red", f"{record.status} -> {record.out}")

    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console)
    try:
        with progress:
            outcome = runner.run(start_from=start_from, progress=progress, on_stage=announce)
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError) as err:
        say("error:", "red", str(err))
        return 2
    console.print(reports.pipeline_table(outcome))
    say("pipeline report:", "green", str(pipeline.out / "pipeline_report.json"))
    return 0 if outcome.ok else 1


def run(
    config: Annotated[Path, typer.Argument(help="Pipeline config YAML (schemas/pipeline.schema.json), e.g. pipelines/libero.yaml.")],
    out: Annotated[Optional[Path], typer.Option("--out", help="Output folder (default: the config's `out`, else outputs/<name>).")] = None,
    executor: Annotated[str, typer.Option(help="local (processes) or ray.")] = "local",
    address: Annotated[Optional[str], typer.Option(help="Ray cluster address (ray executor; default: start a local Ray).")] = None,
    workers: Annotated[Optional[int], typer.Option(help="Parallel shards for regenerate/ingest (default: the config's).")] = None,
    start_from: Annotated[Optional[str], typer.Option("--from", help="Redo this stage (name or id, e.g. annotate) and everything after it.")] = None,
) -> None:
    """Run a whole pipeline; stages whose inputs and settings are unchanged are skipped."""
    raise typer.Exit(run_pipeline(config, out=out, executor=executor, address=address, workers=workers, start_from=start_from))


def register(app: typer.Typer) -> None:
    app.command()(run)
