"""`dvla-data fit-fast`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from dvla_data.cli._console import console, say


def report_tables(report: dict[str, Any]):
    """The report as two rich tables: the summary and the per-dimension errors."""
    from rich.table import Table

    tokens = report["tokens_per_chunk"]
    evaluated = "held-out" if report["evaluated_on"] == "heldout" else "fit (no episode held out)"
    summary = Table(title=f"FAST tokenizer, measured on {evaluated} chunks", show_header=False)
    summary.add_column("metric")
    summary.add_column("value", justify="right")
    rows = [
        ("chunks fitted / evaluated", f"{report['num_fit_chunks']} / {report['num_heldout_chunks'] or report['num_fit_chunks']}"),
        ("episodes fit / held out / too short", f"{report['episodes']['fit']} / {report['episodes']['heldout']} / {report['episodes']['skipped_short']}"),
        ("compression ratio (H x D / mean tokens)", f"{report['compression_ratio']:.2f}"),
        ("tokens per chunk mean / p50 / p99 / max", f"{tokens['mean']:.2f} / {tokens['p50']:g} / {tokens['p99']:g} / {tokens['max']}"),
        ("alphabet (coefficient values)", f"{report['alphabet']['size']} ({report['alphabet']['min_token']}..{report['alphabet']['max_token']})"),
        ("vocabulary trained / size", f"{report['trained_vocab_size']} / {report['vocab_size']}"),
        ("clamped coefficients", f"{report['clamped_coefficients']} ({report['clamped_fraction']:.4%})"),
        ("decode failures", str(report["decode_failures"])),
        ("fit time", f"{report['fit_seconds']:.2f} s ({report['chunks_per_second']:.0f} chunks/s)"),
    ]
    for row in rows:
        summary.add_row(*row)
    errors = Table(title="reconstruction error (original units)")
    for column in ("dimension", "RMSE", "max |error|"):
        errors.add_column(column, justify="left" if column == "dimension" else "right")
    for name, rmse, max_abs in zip(report["action_names"], report["rmse"], report["max_abs_error"]):
        errors.add_row(name, f"{rmse:.5f}", f"{max_abs:.5f}")
    return summary, errors


def fit_fast(
    dataset: Annotated[Path, typer.Argument(help="A LeRobot dataset folder.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for tokenizer.json, processor_config.json, report.json and report.png.")],
    horizon: Annotated[int, typer.Option(help="Actions per chunk (H).")] = 10,
    vocab_size: Annotated[int, typer.Option("--vocab-size", help="BPE vocabulary size (token ids are below it).")] = 2048,
    scale: Annotated[float, typer.Option(help="DCT coefficients are multiplied by this before rounding.")] = 10.0,
    norm: Annotated[str, typer.Option(help="quantile (1st/99th percentiles to [-1, 1], clipped) | meanstd | minmax | none.")] = "quantile",
    dims: Annotated[Optional[str], typer.Option(help="Action dimensions to encode: indices and half-open ranges, e.g. 0:6,6 (default: all).")] = None,
    relative_dims: Annotated[Optional[str], typer.Option("--relative-dims", help="Action dimensions encoded minus the chunk's first observation.state, e.g. 0,1,2.")] = None,
    stride: Annotated[int, typer.Option(help="Frames between the starts of consecutive chunks.")] = 1,
    max_chunks: Annotated[Optional[int], typer.Option("--max-chunks", help="Use at most this many chunks, sampled uniformly (seeded).")] = None,
    holdout: Annotated[float, typer.Option(help="Share of episodes held out to measure the tokenizer (0: measure on the fit chunks).")] = 0.1,
    seed: Annotated[int, typer.Option(help="Seed of the held-out split and of every sample.")] = 0,
    bpe_chunks: Annotated[int, typer.Option("--bpe-chunks", help="BPE merges are learned on at most this many fit chunks (0: all).")] = 50_000,
) -> None:
    """Fit a FAST action tokenizer (DCT + BPE) to a dataset's actions and report its quality."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from dvla_data.stages.fit_fast import FitFastConfig, FitFastStage, parse_index_list

    progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console)
    try:
        config = FitFastConfig(
            dataset=dataset.absolute(),
            out=out,
            horizon=horizon,
            vocab_size=vocab_size,
            scale=scale,
            norm=norm,
            dims=parse_index_list(dims, "--dims") if dims else None,
            relative_dims=parse_index_list(relative_dims, "--relative-dims") if relative_dims else [],
            stride=stride,
            max_chunks=max_chunks,
            holdout=holdout,
            seed=seed,
            bpe_max_chunks=bpe_chunks or None,
        )
        with progress:
            outcome = FitFastStage(config).run(progress=progress)
    except (ValueError, FileNotFoundError) as err:  # bad input or settings: the message says which
        say("error:", "red", str(err))
        raise typer.Exit(2) from None
    for table in report_tables(outcome.report):
        console.print(table)
    files = outcome.report["files"]
    say("tokenizer:", "green", f"{outcome.out / files['tokenizer']} and {files['processor_config']} (load with FastActionTokenizer.load)")
    say("report:   ", "green", str(outcome.out / files["report"]))
    say("plot:     ", "green", str(outcome.out / files["plot"]))
    if not outcome.ok:
        say("decode failures:", "red", f"{outcome.report['decode_failures']} held-out chunks did not round-trip through their own tokens")
    raise typer.Exit(0 if outcome.ok else 1)


def register(app: typer.Typer) -> None:
    """Adds this module's commands to `app`."""
    app.command("fit-fast")(fit_fast)
