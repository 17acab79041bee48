"""`dvla-data subgoals`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from dvla_data.cli._console import console, say


def subgoals(
    dataset: Annotated[Path, typer.Argument(help="A LeRobot dataset folder.")],
    chunk: Annotated[int, typer.Option("--chunk", min=1, help="Action-chunk length C: offsets k are drawn from ceil(0.9C)..floor(1.1C) (5 for LIBERO, 50 for real robots).")],
    seed: Annotated[int, typer.Option(min=0, help="Seed of the offsets; the same seed gives the same offsets.")] = 0,
    camera: Annotated[Optional[str], typer.Option(help="Camera the subgoal images come from (default observation.images.image, the top/agent view).")] = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="Write a new dataset here instead of updating DATASET in place (atomically).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --out dataset.")] = False,
) -> None:
    """Add a subgoal frame to every frame of a dataset: features subgoal_index and subgoal_offset."""
    from dvla_data import lerobot_io
    from dvla_data.stages.subgoals import SubgoalConfig, SubgoalStage

    config = SubgoalConfig(dataset=dataset, chunk=chunk, seed=seed, camera=camera, out=out, overwrite=overwrite)
    try:
        with console.status("writing subgoal_index and subgoal_offset (lerobot copies the dataset; videos are not re-encoded)"):
            outcome = SubgoalStage(config).run()
    except (FileNotFoundError, lerobot_io.OutputExistsError, ValueError) as err:
        say("error:", "red", str(err))
        raise typer.Exit(2) from None
    report = outcome.report
    low, high = report["offset_range"]
    say(
        "subgoals:",
        "green",
        f"{report['frames']} frames in {report['episodes']} episodes; k in {low}..{high} (chunk {report['chunk']}, seed {report['seed']}), "
        f"{report['clamped_frames']} frames clamped to their episode's last frame; camera {report['camera']}",
    )
    say("dataset: ", "green", str(outcome.out))
    say("metadata:", "green", str(outcome.out / lerobot_io.DVLA_META_DIR / "subgoals.json"))


def register(app: typer.Typer) -> None:
    """Adds this module's commands to `app`."""
    app.command()(subgoals)
