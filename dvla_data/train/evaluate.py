"""`dvla eval`: offline metrics on held-out episodes, decoding speed, and closed loop in LIBERO.

Offline, every sampled frame of the chosen episodes is encoded exactly as in training and its
response block decoded from the prefix alone; the report compares the decoded action chunks,
action tokens, reasoning and subgoal tokens with the dataset's. Speed: the same observations
decoded with full attention (the whole sequence recomputed every step) and with the prefix mask
and the prefix's keys/values cached, on the same model and hardware, one observation at a time
(as a robot would ask).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dvla_data import lerobot_io
from dvla_data.reports import validate_report
from dvla_data.train import data as data_mod
from dvla_data.train.config import DataSection
from dvla_data.train.image_tokenizer import FrameReader
from dvla_data.train.model import FULL, PREFIX_CACHE
from dvla_data.train.policy import Policy
from dvla_data.train.sequence import ACTION_SLOT, IMAGE_SLOT
from dvla_data.train.vocab import PAD

REPORT_SCHEMA = "train_eval_report"
EVAL_DIR = "eval"


@dataclass
class EvalConfig:
    run: Path
    dataset: Path | None = None  # offline metrics on this dataset
    episodes: list[int] | None = None  # offline: None -> the run's held-out episodes
    frame_stride: int = 1
    max_samples: int | None = 256  # offline samples, evenly spread over the episodes
    batch_size: int = 32
    speed_samples: int = 8  # observations timed per decoding mode
    sim: str | None = None  # "libero": closed loop
    closed_loop: Any = None  # a closed_loop.ClosedLoopConfig
    device: str | None = None


@dataclass
class EvalOutcome:
    report: dict[str, Any]
    report_path: Path
    plot_path: Path | None
    videos: list[Path] = field(default_factory=list)


class EvalStage:
    def __init__(self, config: EvalConfig, progress: Any = None):
        self.config = config
        self.progress = progress

    def run(self) -> EvalOutcome:
        config = self.config
        if config.dataset is None and config.sim is None:
            raise ValueError("nothing to evaluate: give --dataset DATASET (offline metrics) and/or --sim libero (closed loop)")
        started = time.perf_counter()
        run = Path(config.run).absolute()
        policy = Policy.load(run, config.device)
        out_dir = run / EVAL_DIR
        out_dir.mkdir(parents=True, exist_ok=True)
        report: dict[str, Any] = {"run": str(run), "device": str(policy.device), **_empty_offline()}
        plot_path, prefixes, videos = None, None, []
        if config.dataset is not None:
            offline, prefixes, plot_path = self._offline(policy, Path(config.dataset).absolute(), out_dir)
            report.update(offline)
        if config.sim is not None:
            from dvla_data.train.closed_loop import run_closed_loop

            closed, observed = run_closed_loop(policy, config.closed_loop, out_dir / "videos", self.progress)
            report["success_rate"] = closed["success_rate"]
            report["closed_loop"] = closed
            videos = [Path(e["video"]) for task in closed["tasks"] for e in task["episodes"]]
            if prefixes is None:
                prefixes = observed
        report.update(measure_speed(policy, prefixes[: config.speed_samples]))
        report["seconds"] = round(time.perf_counter() - started, 3)
        validate_report(report, REPORT_SCHEMA)
        report_path = out_dir / "report.json"
        lerobot_io.write_json_atomic(report_path, report)
        return EvalOutcome(report=report, report_path=report_path, plot_path=plot_path, videos=videos)

    # -- offline ------------------------------------------------------------------------------
    def _offline(self, policy: Policy, root: Path, out_dir: Path) -> tuple[dict[str, Any], np.ndarray, Path]:
        config = self.config
        record = policy.run_config
        data = DataSection(**record["config"]["data"])
        reader = FrameReader(root)
        columns = data_mod.read_columns(root, data, reader)
        data_mod.ActionCoding.of(policy.tokenizers.fast, columns, data)  # the dataset's actions fit the policy
        if config.episodes is not None:
            unknown = sorted(set(config.episodes) - set(columns.episode_start))
            if unknown:
                raise ValueError(f"{root}: no episode {', '.join(map(str, unknown))}; it has episodes {min(columns.episode_start)}..{max(columns.episode_start)}")
            episodes, split = sorted(config.episodes), "given"
        elif record["split"]["heldout_episodes"] and Path(record["dataset"]) == root:
            episodes, split = record["split"]["heldout_episodes"], "heldout"
        else:  # the run held nothing out, or this is another dataset: all of it
            episodes = sorted(columns.episode_start)
            split = "train" if Path(record["dataset"]) == root else "other_dataset"
        rows = data_mod.sample_rows(columns, episodes, config.frame_stride)
        if config.max_samples and len(rows) > config.max_samples:
            rows = rows[np.linspace(0, len(rows) - 1, config.max_samples).round().astype(int)]
        samples = data_mod.encode_samples(columns, rows, reader, policy.tokenizers, policy.layout, policy.coding, record["subgoal_camera"], self.progress)

        p = policy.layout.prefix_len
        prefixes, targets = samples.tokens[:, :p], samples.tokens[:, p:]
        bar = self.progress.add_task("decoding", total=len(rows)) if self.progress is not None else None
        responses = []
        for first in range(0, len(rows), config.batch_size):
            responses.append(policy.decode_responses(prefixes[first : first + config.batch_size]))
            if bar is not None:
                self.progress.advance(bar, len(responses[-1]))
        responses = np.concatenate(responses)
        prediction = policy.read_responses(responses, samples.states)
        metrics = offline_metrics(policy, prediction, targets, samples)
        plot_path = out_dir / "actions.png"
        plot_trajectories(plot_path, samples, prediction.chunks, record.get("action_names"))
        return {
            "dataset": str(root),
            "split": split,
            "episodes": [int(e) for e in episodes],
            "samples": int(len(rows)),
            **metrics,
            "plot": str(plot_path),
        }, prefixes, plot_path


def _empty_offline() -> dict[str, Any]:
    keys = ("dataset", "split", "episodes", "samples", "action_rmse", "action_token_accuracy", "reasoning_exact_match",
            "subgoal_token_accuracy", "decode_repairs", "decode_repair_details", "plot")
    return dict.fromkeys(keys)


def offline_metrics(policy: Policy, prediction, targets: np.ndarray, samples: data_mod.Samples) -> dict[str, Any]:
    layout = policy.layout
    responses = prediction.responses
    action_slot = layout.response_span(ACTION_SLOT)
    # Action tokens: every slot position the target fills (FAST tokens, EOA, EOS), not the padding.
    target_actions, predicted_actions = targets[:, action_slot], responses[:, action_slot]
    filled = target_actions != PAD
    subgoal_accuracy = None
    if layout.subgoal:
        image_slot = layout.response_span(IMAGE_SLOT)
        subgoal_accuracy = float((responses[:, image_slot] == targets[:, image_slot]).mean())
    reasoning_match = None
    if layout.reasoning_len:
        reasoning_match = float(np.mean([" ".join(a.split()) == " ".join(b.split()) for a, b in zip(prediction.reasoning, samples.reasoning)]))
    errors = prediction.chunks - samples.action_chunks
    return {
        "action_rmse": np.sqrt((errors**2).mean(axis=(0, 1))).round(6).tolist(),
        "action_token_accuracy": float((predicted_actions == target_actions)[filled].mean()),
        "reasoning_exact_match": reasoning_match,
        "subgoal_token_accuracy": subgoal_accuracy,
        "decode_repairs": int(prediction.structure_repairs + prediction.fast_repairs),
        "decode_repair_details": {"action_slot_structure": int(prediction.structure_repairs), "fast_chunks": int(prediction.fast_repairs),
                                  "cut_targets": int(samples.cut)},
    }


def measure_speed(policy: Policy, prefixes: np.ndarray) -> dict[str, Any]:
    """Actions per second, one observation at a time: full attention vs prefix mask + KV cache,
    interleaved observation by observation so that a change in machine load affects both alike."""
    horizon = policy.tokenizers.fast.time_horizon
    modes = (FULL, PREFIX_CACHE)
    seconds = dict.fromkeys(modes, 0.0)
    for mode in modes:
        policy.decode_responses(prefixes[:1], mode=mode, refresh_every=1)  # warm-up
    for prefix in prefixes:
        for mode in modes:
            started = time.perf_counter()
            policy.decode_responses(prefix[None], mode=mode, refresh_every=1)  # returns numpy: synchronised
            seconds[mode] += time.perf_counter() - started
    rates = {mode: horizon * len(prefixes) / seconds[mode] for mode in modes}
    return {
        "actions_per_second_full": round(rates[FULL], 3),
        "actions_per_second_prefix_cache": round(rates[PREFIX_CACHE], 3),
        "speedup": round(rates[PREFIX_CACHE] / rates[FULL], 3),
        "speed": {"observations": int(len(prefixes)), "decode_steps": policy.decode_steps, "batch_size": 1, "device": str(policy.device),
                  "prefix_tokens": policy.layout.prefix_len, "response_tokens": policy.layout.response_len},
    }


def plot_trajectories(path: Path, samples: data_mod.Samples, predicted: np.ndarray, names: list[str] | None) -> None:
    """Per action dimension, for the first evaluated episode: the true actions and each sample's
    predicted chunk drawn from its frame on."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    episode = samples.episode[0]
    chosen = np.flatnonzero(samples.episode == episode)
    horizon, dims = predicted.shape[1], predicted.shape[2]
    names = names or [f"action {d}" for d in range(dims)]
    fig, axes = plt.subplots(dims, 1, figsize=(9, 1.6 * dims + 0.6), sharex=True, squeeze=False)
    for d, ax in enumerate(axes[:, 0]):
        for n, i in enumerate(chosen):
            steps = samples.frame[i] + np.arange(horizon)
            ax.plot(steps, samples.action_chunks[i, :, d], color="black", lw=1.2, label="true" if n == 0 else None)
            ax.plot(steps, predicted[i, :, d], color="tab:orange", lw=1.0, alpha=0.8, label="predicted" if n == 0 else None)
        ax.set_ylabel(names[d] if d < len(names) else f"action {d}", fontsize=8)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("frame")
    fig.suptitle(f"episode {episode}: true vs predicted action chunks ({len(chosen)} samples, {horizon} steps each)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
