"""`fit-fast`: fit a FAST action tokenizer to a dataset's action chunks and report its quality.

Actions come straight from the parquet files (`lerobot_io.read_columns`). Episodes are split
into fit and held-out sets by episode (seeded); chunks are every `horizon`-frame window inside
an episode. The tokenizer is fitted on the fit chunks and measured on the held-out ones, in the
actions' original units. The output folder gets the tokenizer files, `report.json` and
`report.png`, all written beside it first and moved into place together.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dvla_data import lerobot_io
from dvla_data.reports import validate_report
from dvla_data.tokenizers.chunks import ChunkWindows, episode_bounds, window_starts
from dvla_data.tokenizers.fast import BATCH_CHUNKS, BPE_MAX_CHUNKS, PROCESSOR_CONFIG_FILE, REPORT_FILE, TOKENIZER_FILE, FastActionTokenizer, ProgressStep
from dvla_data.tokenizers.normalize import KINDS, QUANTILE

PLOT_FILE = "report.png"


class FitFastInputError(ValueError):
    """The dataset or the settings cannot give chunks to fit (names what is wrong)."""


@dataclass
class FitFastConfig:
    dataset: Path
    out: Path
    horizon: int = 10
    vocab_size: int = 2048
    scale: float = 10.0
    norm: str = QUANTILE
    dims: list[int] | None = None  # action dimensions to encode, in this order (None: all)
    relative_dims: list[int] = field(default_factory=list)  # encoded as action - the chunk's first state
    stride: int = 1
    max_chunks: int | None = None  # sample this many chunks (fit and held-out together), seeded
    holdout: float = 0.1  # share of episodes held out for the report
    seed: int = 0
    bpe_max_chunks: int | None = BPE_MAX_CHUNKS
    min_frequency: int = 2
    action_feature: str = "action"
    state_feature: str = "observation.state"

    def settings(self) -> dict[str, Any]:
        return {
            "dataset": str(self.dataset),
            "horizon": self.horizon,
            "vocab_size": self.vocab_size,
            "scale": self.scale,
            "norm": self.norm,
            "dims": self.dims,
            "relative_dims": list(self.relative_dims),
            "stride": self.stride,
            "max_chunks": self.max_chunks,
            "holdout": self.holdout,
            "seed": self.seed,
            "bpe_max_chunks": self.bpe_max_chunks,
            "min_frequency": self.min_frequency,
            "action_feature": self.action_feature,
            "state_feature": self.state_feature if self.relative_dims else None,
        }


@dataclass
class FitFastOutcome:
    out: Path
    report: dict[str, Any]
    tokenizer: FastActionTokenizer

    @property
    def ok(self) -> bool:
        return self.report["decode_failures"] == 0


def parse_index_list(text: str, option: str = "--dims") -> list[int]:
    """'0:3,6' -> [0, 1, 2, 6] (half-open ranges A:B or single indices, comma separated)."""
    indices: list[int] = []
    try:
        for part in filter(None, (p.strip() for p in text.split(","))):
            if ":" in part:
                first, end = (int(x) for x in part.split(":"))
                indices.extend(range(first, end))
            else:
                indices.append(int(part))
    except ValueError:
        raise FitFastInputError(f"{option} {text!r}: expected indices or ranges A:B separated by commas") from None
    if not indices:
        raise FitFastInputError(f"{option} {text!r} selects no dimension")
    return indices


@dataclass
class _Split:
    fit: ChunkWindows
    heldout: ChunkWindows
    episodes: dict[str, int]
    heldout_episodes: list[int]


class FitFastStage:
    """Dataset -> `out/` with tokenizer.json, processor_config.json, report.json, report.png."""

    name = "fit_fast"

    def __init__(self, config: FitFastConfig):
        self.config = config

    def run(self, progress: Any = None) -> FitFastOutcome:
        config = self.config
        started = time.perf_counter()
        self._check_settings()
        out = Path(config.out).absolute()
        if out.exists() and not out.is_dir():
            raise FitFastInputError(f"--out {out} is a file, not a folder")
        columns, action_names = self._read()
        split = self._split(columns)
        fit_started = time.perf_counter()
        tokenizer = FastActionTokenizer.fit(
            split.fit,
            scale=config.scale,
            vocab_size=config.vocab_size,
            norm=config.norm,
            bpe_max_chunks=config.bpe_max_chunks,
            min_frequency=config.min_frequency,
            seed=config.seed,
            action_names=action_names,
            fitting=config.settings(),
            progress=progress,
        )
        fit_seconds = time.perf_counter() - fit_started
        evaluated_on = "heldout" if len(split.heldout) else "fit"
        quality = evaluate(tokenizer, split.heldout if len(split.heldout) else split.fit, progress)
        report = {
            "stage": self.name,
            "dataset": str(config.dataset),
            "out": str(out),
            "settings": config.settings(),
            "action_names": tokenizer.action_names,
            "episodes": split.episodes,
            "heldout_episodes": split.heldout_episodes,
            "evaluated_on": evaluated_on,
            "num_fit_chunks": len(split.fit),
            "num_heldout_chunks": len(split.heldout),
            "num_bpe_chunks": tokenizer.fitting["num_bpe_chunks"],
            "alphabet": {"min_token": tokenizer.min_token, "max_token": tokenizer.max_token, "size": tokenizer.max_token - tokenizer.min_token + 1},
            "vocab_size": tokenizer.vocab_size,
            "trained_vocab_size": tokenizer.trained_vocab_size,
            **quality,
            "fit_seconds": round(fit_seconds, 3),
            "chunks_per_second": round(len(split.fit) / max(fit_seconds, 1e-9), 1),
            "seconds": round(time.perf_counter() - started, 3),
            "versions": _versions(),
            "files": {"tokenizer": TOKENIZER_FILE, "processor_config": PROCESSOR_CONFIG_FILE, "report": REPORT_FILE, "plot": PLOT_FILE},
        }
        validate_report(report, "fast_report")
        self._publish(out, tokenizer, report)
        return FitFastOutcome(out=out, report=report, tokenizer=tokenizer)

    def _check_settings(self) -> None:
        c = self.config
        problems = []
        if c.horizon < 1:
            problems.append(f"--horizon must be at least 1, not {c.horizon}")
        if c.stride < 1:
            problems.append(f"--stride must be at least 1, not {c.stride}")
        if c.vocab_size < 1:
            problems.append(f"--vocab-size must be positive, not {c.vocab_size}")
        if not c.scale > 0:
            problems.append(f"--scale must be positive, not {c.scale}")
        if c.norm not in KINDS:
            problems.append(f"--norm {c.norm!r}: choose one of {', '.join(KINDS)}")
        if not 0 <= c.holdout < 1:
            problems.append(f"--holdout must be in [0, 1), not {c.holdout}")
        if c.max_chunks is not None and c.max_chunks < 1:
            problems.append(f"--max-chunks must be at least 1, not {c.max_chunks}")
        if problems:
            raise FitFastInputError("; ".join(problems))

    def _read(self) -> tuple[dict[str, np.ndarray], list[str]]:
        c = self.config
        root = Path(c.dataset)
        if not lerobot_io.is_dataset(root):
            raise FitFastInputError(f"{root}: not a LeRobot dataset (no meta/info.json)")
        features = lerobot_io.read_info(root)["features"]
        if c.action_feature not in features:
            raise FitFastInputError(f"{root}: no feature {c.action_feature!r}; the dataset has {', '.join(sorted(features))}")
        wanted = [c.action_feature]
        if c.relative_dims:
            if c.state_feature not in features:
                raise FitFastInputError(f"{root}: --relative-dims needs {c.state_feature!r}; the dataset has {', '.join(sorted(features))}")
            wanted.append(c.state_feature)
        columns = lerobot_io.read_columns(root, wanted)
        for name in wanted:
            values = columns[name]
            if values.ndim != 2 or not np.issubdtype(values.dtype, np.number):
                raise FitFastInputError(f"{root}: feature {name!r} is not a numeric vector per frame (dtype {values.dtype}, shape {list(values.shape[1:])})")
            bad = ~np.isfinite(values)
            if bad.any():
                row, dim = np.argwhere(bad)[0]
                raise FitFastInputError(
                    f"{root}: {name}[{dim}] is {values[row, dim]} at episode {columns['episode_index'][row]}, "
                    f"frame {columns['frame_index'][row]} ({int(bad.any(axis=1).sum())} frames have non-finite values)"
                )
        names = features[c.action_feature].get("names")
        action_dim = columns[c.action_feature].shape[1]
        if not (isinstance(names, list) and len(names) == action_dim and all(isinstance(n, str) for n in names)):
            names = [f"{c.action_feature}_{i}" for i in range(action_dim)]
        dims = self._dims(action_dim, columns.get(c.state_feature))
        columns["values"] = columns[c.action_feature][:, dims]
        if c.relative_dims:
            offsets = np.zeros_like(columns["values"])
            for i in c.relative_dims:
                offsets[:, dims.index(i)] = columns[c.state_feature][:, i]
            columns["offsets"] = offsets
        return columns, [names[i] for i in dims]

    def _dims(self, action_dim: int, state: np.ndarray | None) -> list[int]:
        c = self.config
        dims = list(range(action_dim)) if c.dims is None else list(c.dims)
        outside = [i for i in dims if not 0 <= i < action_dim]
        if outside:
            raise FitFastInputError(f"--dims {outside} outside the {action_dim} dimensions of {c.action_feature!r}")
        if len(set(dims)) != len(dims):
            raise FitFastInputError(f"--dims {dims} names a dimension twice")
        unselected = [i for i in c.relative_dims if i not in dims]
        if unselected:
            raise FitFastInputError(f"--relative-dims {unselected} are not among the encoded --dims {dims}")
        if state is not None and c.relative_dims and max(c.relative_dims) >= state.shape[1]:
            raise FitFastInputError(f"--relative-dims {list(c.relative_dims)}: {c.state_feature!r} has only {state.shape[1]} dimensions")
        return dims

    def _split(self, columns: dict[str, np.ndarray]) -> _Split:
        c = self.config
        episode_ids, firsts, lengths = episode_bounds(columns["episode_index"])
        long_enough = lengths >= c.horizon
        if not long_enough.any():
            raise FitFastInputError(f"--horizon {c.horizon} is longer than every episode (the longest has {lengths.max()} frames)")
        eligible = np.flatnonzero(long_enough)
        heldout_count = 0 if c.holdout == 0 else max(1, round(c.holdout * len(eligible)))
        if heldout_count >= len(eligible):
            raise FitFastInputError(
                f"--holdout {c.holdout} leaves no episode to fit: {len(eligible)} episode(s) have at least {c.horizon} frames; "
                "pass --holdout 0 to report on the fit chunks"
            )
        rng = np.random.default_rng([c.seed, 0])
        heldout_episodes = np.zeros(len(firsts), bool)
        heldout_episodes[rng.choice(eligible, size=heldout_count, replace=False)] = True
        starts = window_starts(firsts, lengths, c.horizon, c.stride)
        is_heldout = heldout_episodes[np.searchsorted(firsts, starts, side="right") - 1]
        if c.max_chunks is not None and c.max_chunks < len(starts):
            keep = np.sort(rng.choice(len(starts), size=c.max_chunks, replace=False))
            starts, is_heldout = starts[keep], is_heldout[keep]
        windows = ChunkWindows(columns["values"], starts, c.horizon, columns.get("offsets"))
        return _Split(
            fit=windows.subset(np.flatnonzero(~is_heldout)),
            heldout=windows.subset(np.flatnonzero(is_heldout)),
            episodes={
                "total": len(firsts),
                "fit": int((long_enough & ~heldout_episodes).sum()),
                "heldout": heldout_count,
                "skipped_short": int((~long_enough).sum()),
            },
            heldout_episodes=episode_ids[heldout_episodes].tolist(),
        )

    def _publish(self, out: Path, tokenizer: FastActionTokenizer, report: dict[str, Any]) -> None:
        staging = out.with_name(out.name + ".dvla-partial")
        shutil.rmtree(staging, ignore_errors=True)
        try:
            tokenizer.save(staging, report=report)
            write_plot(report, staging / PLOT_FILE)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        if not out.exists():
            os.replace(staging, out)
            return
        for name in (TOKENIZER_FILE, PROCESSOR_CONFIG_FILE, REPORT_FILE, PLOT_FILE):  # leave other files be
            os.replace(staging / name, out / name)
        shutil.rmtree(staging)


def evaluate(tokenizer: FastActionTokenizer, windows: ChunkWindows, progress: Any = None) -> dict[str, Any]:
    """Round-trip `windows` through the tokenizer; errors in the chunks' original units.

    A decode failure is a chunk whose own tokens did not decode to exactly its (clamped)
    coefficients, or needed a repair: both mean the tokenizer lost information.
    """
    dim = tokenizer.action_dim
    squared = np.zeros(dim)
    max_abs = np.zeros(dim)
    token_counts = np.zeros(len(windows), np.int64)
    clamped = failures = 0
    done = 0
    with ProgressStep(progress, "held-out round trip", len(windows)) as step:
        for batch in windows.batches(BATCH_CHUNKS):
            ids, encode_info = tokenizer.encode(batch, return_info=True)
            coefficients, decode_info = tokenizer.coefficients_from_tokens(ids)
            expected, _ = tokenizer.quantize(batch)
            failures += int((decode_info.repaired | (coefficients != expected).any(axis=1)).sum())
            error = tokenizer.dequantize(coefficients) - batch
            squared += (error**2).sum(axis=(0, 1))
            max_abs = np.maximum(max_abs, np.abs(error).max(axis=(0, 1)))
            token_counts[done : done + len(batch)] = [len(i) for i in ids]
            clamped += encode_info.clamped_coefficients
            done += len(batch)
            step.advance(len(batch))
    coefficients_total = len(windows) * tokenizer.time_horizon * dim
    mean_tokens = float(token_counts.mean())
    lengths, counts = np.unique(token_counts, return_counts=True)
    return {
        "compression_ratio": round(tokenizer.time_horizon * dim / mean_tokens, 4),
        "tokens_per_chunk": {
            "mean": round(mean_tokens, 4),
            "p50": float(np.percentile(token_counts, 50)),
            "p99": float(np.percentile(token_counts, 99)),
            "max": int(token_counts.max()),
        },
        "tokens_per_chunk_histogram": [[int(n), int(k)] for n, k in zip(lengths, counts)],
        "rmse": np.sqrt(squared / (len(windows) * tokenizer.time_horizon)).tolist(),
        "max_abs_error": max_abs.tolist(),
        "clamped_coefficients": clamped,
        "clamped_fraction": clamped / coefficients_total,
        "decode_failures": failures,
    }


def write_plot(report: dict[str, Any], path: Path) -> Path:
    """Held-out tokens-per-chunk histogram and per-dimension errors, as a PNG (Agg, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(11, 4.2), layout="constrained")
    FigureCanvasAgg(figure)
    tokens, errors = figure.subplots(1, 2, width_ratios=[1, 1.4])
    lengths, counts = zip(*report["tokens_per_chunk_histogram"])
    tokens.bar(lengths, counts, width=0.85, color="#4c72b0")
    stats = report["tokens_per_chunk"]
    tokens.axvline(stats["mean"], color="#c44e52", linestyle="--", label=f"mean {stats['mean']:.2f}")
    evaluated = {"heldout": ("held-out", report["num_heldout_chunks"]), "fit": ("fit", report["num_fit_chunks"])}[report["evaluated_on"]]
    tokens.set(xlabel="tokens per chunk", ylabel="chunks", title=f"{evaluated[0]} chunks ({evaluated[1]}), compression {report['compression_ratio']:.1f}x")
    tokens.legend()
    names = report["action_names"]
    x = np.arange(len(names))
    errors.bar(x - 0.2, report["rmse"], width=0.4, label="RMSE", color="#4c72b0")
    errors.bar(x + 0.2, report["max_abs_error"], width=0.4, label="max |error|", color="#dd8452")
    errors.set_xticks(x, names, rotation=30, ha="right")
    errors.set(ylabel="error (original units)", title="reconstruction error per dimension")
    errors.legend()
    figure.suptitle(f"FAST tokenizer: horizon {report['settings']['horizon']}, scale {report['settings']['scale']:g}, vocab {report['vocab_size']}, norm {report['settings']['norm']}")
    figure.savefig(path, dpi=100)
    return path


def _versions() -> dict[str, str]:
    import scipy
    import tokenizers

    return {"tokenizers": tokenizers.__version__, "scipy": scipy.__version__, "numpy": np.__version__}
