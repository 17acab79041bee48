"""`dvla-data ingest`: robot recordings (ROS1 bags, rosbag2 folders, MCAP) into a LeRobot dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from dvla_data.cli._console import console, say


CAMERA_PREFIX = "observation.images."


def _short(name: str) -> str:
    return name.removeprefix(CAMERA_PREFIX).replace("stale " + CAMERA_PREFIX, "stale ").replace("_", " ") if name.startswith(("stale", CAMERA_PREFIX)) else name.replace("_", " ")


def files_table(report: dict[str, Any]):
    from rich import box
    from rich.table import Table

    table = Table(title="ingest", box=box.SIMPLE_HEAD)
    table.add_column("recording", overflow="fold", min_width=18)
    table.add_column("kind", no_wrap=True)
    table.add_column("status", no_wrap=True)
    for column in ("episodes", "frames", "dropped"):
        table.add_column(column, justify="right", no_wrap=True)
    for f in report["files"]:
        name = Path(f["path"]).name
        if f["status"] != "ok":
            table.add_row(name, f.get("kind", "-"), "[red]error[/red]", "-", "-", "-")
            continue
        table.add_row(name, f["kind"], "ok", str(f["episodes"]), str(f["frames"]), str(f["dropped"]["total"]))
    totals = report["totals"]
    table.add_row("total", "", f"{totals['ok']}/{totals['files']} ok", str(totals["episodes"]), str(totals["frames"]), str(totals["dropped"]))
    return table


def drop_reasons(report: dict[str, Any]) -> str:
    """Dropped frames per reason over all recordings (a frame can have several reasons)."""
    reasons: dict[str, int] = {}
    for f in report["files"]:
        for reason, count in f.get("dropped", {}).get("reasons", {}).items():
            reasons[reason] = reasons.get(reason, 0) + count
    return ", ".join(f"{_short(reason)} {count}" for reason, count in reasons.items() if count) or "none"


def streams_table(report: dict[str, Any]):
    """Per stream over all ingested recordings: rate, staleness limit, skew of the chosen samples."""
    from rich import box
    from rich.table import Table

    rows: dict[str, dict[str, Any]] = {}
    for f in report["files"]:
        for s in f.get("streams", []):
            row = rows.setdefault(s["name"], {"messages": 0, "rates": [], "max_age": s["max_age_ms"], "max": 0.0, "sum": 0.0, "frames": 0, "stale": 0})
            row["messages"] += s["messages"]
            row["rates"].append(s["rate_hz"] or 0.0)
            row["max"] = max(row["max"], s["skew_ms"]["max"])
            row["sum"] += s["skew_ms"]["mean"] * f["frames"]
            row["frames"] += f["frames"]
            row["stale"] += s["stale_frames"]
    table = Table(title="sync: skew = frame time - time of the message taken (ms)", box=box.SIMPLE_HEAD)
    table.add_column("stream", no_wrap=True)
    for column in ("msgs", "Hz", "max age", "max skew", "mean skew", "stale"):
        table.add_column(column, justify="right")
    for name, row in rows.items():
        table.add_row(
            _short(name), str(row["messages"]), f"{sum(row['rates']) / len(row['rates']):.1f}", f"{row['max_age']:.1f}",
            f"{row['max']:.1f}", f"{row['sum'] / max(row['frames'], 1):.1f}", str(row["stale"]),
        )
    return table


def run_ingest(config) -> int:
    """Run the stage with progress bars, print the report; the exit code (0 ok, 1 something
    failed, 2 bad usage or input)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from dvla_data import lerobot_io
    from dvla_data.sources.bags import BagInputError
    from dvla_data.stages.ingest import IngestConfigError, IngestStage

    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console)
    try:
        with progress:
            outcome = IngestStage(config).run(progress=progress)
    except (BagInputError, IngestConfigError, lerobot_io.OutputExistsError, ValueError) as err:
        say("error:", "red", str(err))
        return 2
    console.print(files_table(outcome.report))
    if outcome.report["totals"]["ok"]:
        console.print(streams_table(outcome.report))
        say("dropped frames:", "bold", drop_reasons(outcome.report))
    for error in outcome.errors:
        where = " ".join(p for p in (error.get("path"), error.get("topic") and f"topic {error['topic']}", error.get("field") and f"field {error['field']}") if p)
        say("skipped", "red", f"{where}: {error['error']}")
    if outcome.out is None:
        say("no dataset written:", "red", "no recording was ingested")
        return 1
    totals = outcome.report["totals"]
    say("dataset:", "green", f"{outcome.out} ({totals['episodes']} episodes, {totals['frames']} frames)")
    say("report: ", "green", str(outcome.out / lerobot_io.DVLA_META_DIR / "ingest_report.json"))
    return 0 if outcome.ok else 1


def ingest(
    paths: Annotated[list[Path], typer.Argument(help="Recordings: ROS1 .bag files, rosbag2 folders (sqlite3 or mcap), .mcap files, or folders of them.", metavar="PATH", show_default=False)],
    config: Annotated[Path, typer.Option("--config", help="Ingest config YAML (topics -> features), e.g. pipelines/franka_ingest.yaml.")],
    out: Annotated[Path, typer.Option("--out", help="Output dataset folder.")],
    workers: Annotated[Optional[int], typer.Option(help="Recordings processed in parallel; the output does not depend on it. Default: the config's, else 1.")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing output.")] = False,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run without redoing finished recordings.")] = False,
) -> None:
    """Ingest robot recordings into a LeRobot dataset, time-synchronised to a fixed fps."""
    from dvla_data.stages.ingest import IngestConfig, IngestConfigError

    try:
        ingest_config = IngestConfig.from_yaml(config, paths=[p.absolute() for p in paths], out=out, workers=workers, overwrite=overwrite, resume=resume)
    except IngestConfigError as err:
        say("error:", "red", str(err))
        raise typer.Exit(2) from None
    raise typer.Exit(run_ingest(ingest_config))


def register(app: typer.Typer) -> None:
    """Adds this module's commands to `app`."""
    app.command()(ingest)
