"""`dvla-data annotate`: a sub-task text for every few seconds of every episode."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from dvla_data.cli._console import console, say


def annotate_table(report: dict[str, Any]):
    from rich.table import Table

    totals, latency = report["totals"], report["latency_s"]
    settings = report["settings"]
    title = f"annotate ({settings['labeler']}" + (f", {settings['model']}" if settings["model"] else "") + ")"
    table = Table(title=title)
    for column in ("episodes", "segments", "labeled", "failed", "cache hits", "model calls", "mean latency", "p95 latency"):
        table.add_column(column, justify="right")
    seconds = lambda value: "-" if value is None else f"{value * 1000:.0f} ms"  # noqa: E731
    table.add_row(
        *(str(totals[k]) for k in ("episodes", "segments", "labeled", "failed", "cache_hits", "model_calls")),
        seconds(latency["mean"]),
        seconds(latency["p95"]),
    )
    return table


def annotate(
    dataset: Annotated[Path, typer.Argument(help="The LeRobot dataset to annotate (updated in place, atomically, unless --out is given).")],
    labeler: Annotated[str, typer.Option("--labeler", help="openai | heuristic | replay | a labeler registered under the 'dvla_data.labelers' entry-point group.")] = "heuristic",
    segment_seconds: Annotated[float, typer.Option("--segment-seconds", help="Segment length in seconds; the last, shorter segment of an episode is kept.")] = 3.0,
    frames_per_segment: Annotated[int, typer.Option("--frames-per-segment", help="Frames sampled from each segment and shown to the labeler.")] = 4,
    base_url: Annotated[Optional[str], typer.Option("--base-url", help="openai: the server's base URL, e.g. http://127.0.0.1:8000/v1.")] = None,
    model: Annotated[Optional[str], typer.Option("--model", help="openai: the model name the server serves.")] = None,
    api_key_env: Annotated[Optional[str], typer.Option("--api-key-env", help="openai: environment variable holding the API key, e.g. OPENAI_API_KEY (default: no key, as local servers need).")] = None,
    concurrency: Annotated[int, typer.Option("--concurrency", help="Episodes labeled at once (requests in flight).")] = 4,
    replay_file: Annotated[Optional[Path], typer.Option("--replay-file", help="replay: an annotations.jsonl from an earlier run (default: the dataset's own).")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Write the annotated dataset here instead of updating DATASET in place.")] = None,
    camera: Annotated[Optional[str], typer.Option("--camera", help="Camera whose frames the labeler sees (default: the first, the top/agent view).")] = None,
    cache_dir: Annotated[Optional[Path], typer.Option("--cache-dir", envvar="DVLA_ANNOTATE_CACHE", help="Reply cache (default: DATASET.dvla-cache/annotate beside the dataset).")] = None,
    timeout: Annotated[float, typer.Option("--timeout", help="openai: seconds to wait for one reply before retrying.")] = 60.0,
    allow_failed: Annotated[bool, typer.Option("--allow-failed", help="Write the dataset even if some segments failed (they get no label); the exit code is still 1.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing --out.")] = False,
) -> None:
    """Label every segment of every episode with its sub-task: a per-frame `reasoning` text and lerobot's `language_persistent` rows."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from dvla_data import lerobot_io
    from dvla_data.labelers import UnknownLabelerError
    from dvla_data.stages.annotate import AnnotateConfig, AnnotateStage

    config = AnnotateConfig(
        dataset=dataset,
        labeler=labeler,
        segment_seconds=segment_seconds,
        frames_per_segment=frames_per_segment,
        out=out,
        base_url=base_url,
        model=model,
        api_key_env=api_key_env,
        concurrency=concurrency,
        replay_file=replay_file,
        camera=camera,
        cache_dir=cache_dir,
        timeout_s=timeout,
        allow_failed=allow_failed,
        overwrite=overwrite,
    )
    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console)
    try:
        with progress:
            outcome = AnnotateStage(config).run(progress=progress)
    except (FileNotFoundError, lerobot_io.OutputExistsError, UnknownLabelerError, ValueError) as err:
        say("error:", "red", str(err))
        raise typer.Exit(2) from None
    console.print(annotate_table(outcome.report))
    for failure in outcome.report["failures"]:
        where = f"episode {failure['episode_index']} segment {failure['segment_index']} (frames {failure['start_frame']}-{failure['end_frame']})"
        say("failed", "red", f"{where}: {failure['error']}")
    if outcome.out is None:
        say("not written:", "red", f"{outcome.report['totals']['failed']} segments have no label; re-run to retry them (labels so far are cached) or pass --allow-failed")
    else:
        say("dataset:", "green", str(outcome.out))
        say("annotations:", "green", str(outcome.out / lerobot_io.DVLA_META_DIR / "annotations.jsonl"))
    raise typer.Exit(0 if outcome.ok else 1)


def register(app: typer.Typer) -> None:
    """Adds this module's commands to `app`."""
    app.command()(annotate)
