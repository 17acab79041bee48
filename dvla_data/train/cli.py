"""`dvla`: fit the image tokenizer, train a discrete-diffusion policy, evaluate it.

Exit codes: 0 ok, 1 the job ran but something failed, 2 usage or input errors.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from dvla_data.cli._console import console, say

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Train and evaluate multimodal chain-of-thought discrete-diffusion policies on dvla-data datasets.")


def _progress(*extra):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), *extra, TimeElapsedColumn(), TimeRemainingColumn(), console=console)


def _loss_column():
    from rich.progress import ProgressColumn
    from rich.text import Text

    class LossColumn(ProgressColumn):
        """The training bar's latest logged loss (other bars have none)."""

        def render(self, task) -> Text:
            loss = task.fields.get("loss")
            return Text("" if loss is None else f"loss {loss:.4f}")

    return LossColumn()


def _input_errors() -> tuple[type[BaseException], ...]:
    from jsonschema import ValidationError

    from dvla_data.lerobot_io import OutputExistsError
    from dvla_data.sim.envs import AssetsError

    return (FileNotFoundError, ValueError, OutputExistsError, AssetsError, ValidationError)


@app.command("fit-image-tokenizer")
def fit_image_tokenizer(
    dataset: Annotated[Path, typer.Argument(help="A LeRobot dataset whose camera frames the codebook is fitted on.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for the tokenizer (codebook.safetensors, image_tokenizer.json).")],
    image_size: Annotated[int, typer.Option(help="Frames are resized to this square size.")] = 256,
    patch_size: Annotated[int, typer.Option(help="Side of the square patch each token stands for (256/16: 16x16 = 256 tokens).")] = 16,
    codebook_size: Annotated[int, typer.Option(help="Number of codes (image vocabulary size).")] = 512,
    cameras: Annotated[Optional[str], typer.Option(help="Comma-separated camera features (default: all).")] = None,
    max_frames: Annotated[int, typer.Option(help="Frames sampled from the dataset (each with every camera).")] = 1000,
    max_patches: Annotated[int, typer.Option(help="Patches k-means is fitted on.")] = 100_000,
    iterations: Annotated[int, typer.Option(help="k-means iterations.")] = 20,
    seed: Annotated[int, typer.Option(help="Seed for frame sampling and k-means.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing --out.")] = False,
) -> None:
    """Fit the default image tokenizer (a VQ codebook over patches) on a dataset's frames."""
    from dvla_data.train.image_tokenizer import FitImageTokenizerConfig, FitImageTokenizerStage

    config = FitImageTokenizerConfig(
        dataset=dataset, out=out, image_size=image_size, patch_size=patch_size, codebook_size=codebook_size,
        cameras=[c.strip() for c in cameras.split(",") if c.strip()] if cameras else None,
        max_frames=max_frames, max_patches=max_patches, iterations=iterations, seed=seed, overwrite=overwrite,
    )
    try:
        with _progress() as progress:
            outcome = FitImageTokenizerStage(config, progress=progress).run()
    except _input_errors() as err:
        say("error:", "red", str(err))
        raise typer.Exit(2)
    report = outcome.report
    say("image tokenizer:", "green", f"{outcome.out} ({outcome.tokenizer.num_tokens} tokens per image, {outcome.tokenizer.vocab_size} codes)")
    say("reconstruction:", "bold", f"{report['psnr_db']:.2f} dB PSNR on {report['psnr_on']}, fitted on {report['images']} images in {report['seconds']:.1f} s")


@app.command()
def train(
    dataset: Annotated[Path, typer.Argument(help="A LeRobot dataset (with subgoal_index and reasoning for the CoT policy).")],
    fast: Annotated[Path, typer.Option("--fast", help="FAST tokenizer folder from `dvla-data fit-fast`.")],
    image_tokenizer: Annotated[Path, typer.Option("--image-tokenizer", help="Image tokenizer folder from `dvla fit-image-tokenizer`.")],
    out: Annotated[Path, typer.Option("--out", help="The run folder.")],
    config: Annotated[Optional[Path], typer.Option("--config", help="Run config YAML (default: the shipped configs/tiny.yaml).")] = None,
    steps: Annotated[Optional[int], typer.Option(help="Training steps (overrides train.steps).")] = None,
    prefix_mask: Annotated[Optional[bool], typer.Option("--prefix-mask/--no-prefix-mask", help="Block-causal attention (default: train.prefix_mask).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the run in --out from its checkpoint.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Discard an existing run in --out.")] = False,
    device: Annotated[Optional[str], typer.Option(help="cuda, cpu, ... (default: CUDA when available).")] = None,
) -> None:
    """Train a multimodal-CoT discrete-diffusion policy."""
    from dvla_data.train.trainer import LOG_FILE, TrainConfig, TrainingDiverged, TrainStage

    stage_config = TrainConfig(dataset=dataset, fast=fast, image_tokenizer=image_tokenizer, out=out, config=config, steps=steps,
                               prefix_mask=prefix_mask, resume=resume, overwrite=overwrite, device=device)
    try:
        with _progress(_loss_column()) as progress:
            outcome = TrainStage(stage_config, progress=progress).run()
    except TrainingDiverged as err:
        say("training failed:", "red", str(err))
        raise typer.Exit(1)
    except _input_errors() as err:
        say("error:", "red", str(err))
        raise typer.Exit(2)
    resumed = f", resumed from step {outcome.resumed_from}" if outcome.resumed_from else ""
    say("trained:", "green", f"{outcome.steps} steps on {outcome.samples} samples ({outcome.device}{resumed}); loss {outcome.first_loss} -> {outcome.last_loss}")
    say("run:", "green", str(outcome.out))
    say("log:", "green", str(outcome.out / LOG_FILE))


def _episode_list(text: str) -> list[int]:
    episodes = []
    for part in text.replace(" ", ",").split(","):
        if not part:
            continue
        low, _, high = part.partition("-")
        if not low.isdigit() or (high and not high.isdigit()):
            raise typer.BadParameter(f"{text!r}: expected episode numbers like 0,3,5-7")
        episodes.extend(range(int(low), int(high or low) + 1))
    return episodes


@app.command("eval")
def evaluate(
    run: Annotated[Path, typer.Argument(help="A run folder from `dvla train`.")],
    dataset: Annotated[Optional[Path], typer.Option("--dataset", help="Dataset for the offline metrics.")] = None,
    episodes: Annotated[Optional[str], typer.Option(help="Offline: episodes like 0,3,5-7 (default: the run's held-out ones). With --sim: episodes per task.")] = None,
    frame_stride: Annotated[int, typer.Option(help="Offline: every k-th frame of an episode is a sample.")] = 1,
    max_samples: Annotated[int, typer.Option(help="Offline: at most this many samples, evenly spread.")] = 256,
    speed_samples: Annotated[int, typer.Option(help="Observations timed per decoding mode.")] = 8,
    sim: Annotated[Optional[str], typer.Option(help="Closed loop in a simulator: libero.")] = None,
    suite: Annotated[str, typer.Option(help="LIBERO suite.")] = "libero_object",
    tasks: Annotated[Optional[str], typer.Option(help="Comma-separated task numbers or names of the suite (default: all).")] = None,
    max_steps: Annotated[Optional[int], typer.Option(help="Closed loop: step limit per episode (default: the suite's).")] = None,
    execute_steps: Annotated[Optional[int], typer.Option(help="Closed loop: actions executed per predicted chunk (default: all).")] = None,
    libero_assets: Annotated[Optional[Path], typer.Option("--libero-assets", envvar="DVLA_LIBERO_ASSETS", help="LIBERO assets folder (never downloaded).")] = None,
    device: Annotated[Optional[str], typer.Option(help="cuda, cpu, ... (default: CUDA when available).")] = None,
) -> None:
    """Evaluate a run: offline metrics, decoding speed, and closed loop in LIBERO."""
    from dvla_data.train.closed_loop import ClosedLoopConfig
    from dvla_data.train.evaluate import EvalConfig, EvalStage

    if sim is not None and sim != "libero":
        raise typer.BadParameter(f"--sim {sim!r}: only 'libero' is supported")
    closed_loop = None
    offline_episodes = None
    if sim is not None:
        if episodes is not None and not episodes.isdigit():
            raise typer.BadParameter(f"--episodes {episodes!r}: with --sim it is the number of episodes per task")
        closed_loop = ClosedLoopConfig(
            suite=suite, tasks=[t.strip() for t in tasks.split(",") if t.strip()] if tasks else None, episodes=int(episodes or 1),
            max_steps=max_steps, execute_steps=execute_steps, libero_assets=libero_assets,
        )
    elif episodes is not None:
        offline_episodes = _episode_list(episodes)
    config = EvalConfig(run=run, dataset=dataset, episodes=offline_episodes, frame_stride=frame_stride, max_samples=max_samples,
                        speed_samples=speed_samples, sim=sim, closed_loop=closed_loop, device=device)
    try:
        with _progress() as progress:
            outcome = EvalStage(config, progress=progress).run()
    except _input_errors() as err:
        say("error:", "red", str(err))
        raise typer.Exit(2)
    console.print(_report_table(outcome.report))
    say("report:", "green", str(outcome.report_path))
    if outcome.plot_path is not None:
        say("plot:", "green", str(outcome.plot_path))
    for video in outcome.videos:
        say("video:", "green", str(video))


def _report_table(report: dict):
    from rich.table import Table

    table = Table(title="dvla eval")
    table.add_column("metric")
    table.add_column("value", justify="right")

    def show(value) -> str:
        if value is None:
            return "-"
        if isinstance(value, list):
            return ", ".join(f"{v:.4f}" for v in value)
        return f"{value:.4f}" if isinstance(value, float) else str(value)

    for key in ("split", "samples", "action_rmse", "action_token_accuracy", "reasoning_exact_match", "subgoal_token_accuracy",
                "decode_repairs", "actions_per_second_full", "actions_per_second_prefix_cache", "speedup"):
        table.add_row(key, show(report.get(key)))
    for task, rate in (report.get("success_rate") or {}).items():
        table.add_row(f"success: {task}", f"{rate:.2f}")
    return table


def main() -> None:
    app()
