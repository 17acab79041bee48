"""`dvla-data regenerate` and `dvla-data demo`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from dvla_data.cli._console import console, say

DEMO_OUT = Path("outputs/demo")


def _run_regenerate(config) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from dvla_data import lerobot_io, reports
    from dvla_data.sim.envs import AssetsError
    from dvla_data.sources.demo_files import DemoInputError
    from dvla_data.stages.regenerate import RegenerateStage

    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console)
    try:
        with progress:
            outcome = RegenerateStage(config).run(progress=progress)
    except (AssetsError, DemoInputError, lerobot_io.OutputExistsError, ValueError) as err:
        say("error:", "red", str(err))
        return 2
    console.print(reports.regenerate_table(outcome.report))
    console.print(reports.fidelity_table(outcome.report))
    for error in outcome.errors:
        where = error.get("source_file", "") + (f" [{error['demo_key']}]" if error.get("demo_key") else "")
        say("skipped", "red", f"{where}: {error['error']}")
    if outcome.out is None:
        say("no dataset written:", "red", "no demo was kept")
        return 1
    totals = outcome.report["totals"]
    say("dataset:", "green", f"{outcome.out} ({totals['kept']} episodes, {totals['frames']} frames)")
    say("report: ", "green", str(outcome.out / lerobot_io.DVLA_META_DIR / "regenerate_report.json"))
    return 0 if outcome.ok else 1


def regenerate(
    raw: Annotated[Path, typer.Argument(help="A raw demo file (LIBERO <task>_demo.hdf5 or robosuite/robomimic demo.hdf5), or a folder of them.")],
    out: Annotated[Path, typer.Option("--out", help="Output dataset folder.")],
    resolution: Annotated[int, typer.Option(help="Camera image height and width.")] = 256,
    noop_filter: Annotated[str, typer.Option("--noop-filter", help="openvla | at-rest | off | auto (openvla for LIBERO, at-rest for robosuite).")] = "auto",
    rest_velocity: Annotated[float, typer.Option("--rest-velocity", help="at-rest: joint-velocity norm below which the simulation counts as still.")] = 1e-3,
    settle_steps: Annotated[Optional[int], typer.Option("--settle-steps", help="Gripper-open no-op steps after reset (default: 10 for LIBERO, 0 for robosuite).")] = None,
    libero_assets: Annotated[Optional[Path], typer.Option("--libero-assets", envvar="DVLA_LIBERO_ASSETS", help="LIBERO assets folder (never downloaded).")] = None,
    workers: Annotated[int, typer.Option(help="Parallel replay processes; the output does not depend on it.")] = 1,
    render_every_step: Annotated[bool, typer.Option("--render-every-step", help="Render every step in one pass, as OpenVLA's script (slower, same result).")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing output.")] = False,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run without redoing finished demos.")] = False,
) -> None:
    """Replay raw LIBERO / robosuite demos in simulation into a LeRobot dataset."""
    from dvla_data.stages.regenerate import RegenerateConfig

    config = RegenerateConfig(
        raw=raw.absolute(),
        out=out,
        resolution=resolution,
        noop_filter=noop_filter,
        rest_velocity=rest_velocity,
        settle_steps=settle_steps,
        libero_assets=libero_assets,
        workers=workers,
        render_every_step=render_every_step,
        overwrite=overwrite,
        resume=resume,
    )
    raise typer.Exit(_run_regenerate(config))


def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder of the demo pipeline (re-runs skip unchanged stages).")] = DEMO_OUT,
    workers: Annotated[int, typer.Option(help="Parallel replay processes.")] = 2,
) -> None:
    """The whole recipe on robosuite's Lift human demos (shipped inside robosuite), offline:
    regenerate -> subgoals -> annotate (heuristic) -> fit-fast (pipelines/robosuite_lift.yaml)."""
    from dvla_data import lerobot_io
    from dvla_data.cli.run import run_pipeline
    from dvla_data.pipeline import DEMO_PIPELINE, load_pipeline
    from dvla_data.sources.demo_files import robosuite_lift_demo_file

    say("demo input:", "bold", f"{robosuite_lift_demo_file()} (robosuite's Lift human demonstrations)")
    say("pipeline:  ", "bold", str(DEMO_PIPELINE))
    code = run_pipeline(DEMO_PIPELINE, out=out, workers=workers)
    if code == 0:
        pipeline = load_pipeline(DEMO_PIPELINE, out=out)
        last_dataset = out / [s for s in pipeline.stages if s.kind != "fit-fast"][-1].id
        dataset = lerobot_io.load_dataset(last_dataset.absolute())
        say(
            "final dataset, loaded with lerobot:",
            "green",
            f"{last_dataset} ({dataset.num_episodes} episodes, {dataset.num_frames} frames at {dataset.fps} fps; features: {', '.join(dataset.features)})",
        )
    raise typer.Exit(code)


def register(app: typer.Typer) -> None:
    app.command()(regenerate)
    app.command()(demo)
