"""`dvla train`: fit the text and state tokenizers, encode the samples once, then train the
policy with the masked-diffusion loss.

A run folder: `config.json` (written once the run is prepared), `tokenizers/`, `cache/samples.npz`
(the encoded training sequences), `checkpoint/` (weights, optimizer and random states, step) and
`train_log.jsonl` (one line per logged step: the mean loss since the previous line). `--resume`
continues from the checkpoint with the same random stream, so an interrupted run ends where an
uninterrupted one does.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from dvla_data import lerobot_io
from dvla_data.train import data as data_mod
from dvla_data.train.config import RunConfig, load_config
from dvla_data.train.image_tokenizer import FrameReader, load_image_tokenizer
from dvla_data.train.model import DiffusionTransformer, ModelConfig, diffusion_loss, prefix_attention_mask
from dvla_data.train.policy import CHECKPOINT_DIR, CONFIG_FILE, MODEL_FILE, PREVIOUS_CHECKPOINT_DIR, checkpoint_dir, pick_device, slot_vocab
from dvla_data.train.sequence import Layout

LOG_FILE = "train_log.jsonl"
SAMPLES_FILE = Path("cache") / "samples.npz"
OPTIMIZER_FILE = "optimizer.safetensors"
STATE_FILE = "trainer_state.json"


@dataclass
class TrainConfig:
    dataset: Path
    fast: Path  # a `dvla-data fit-fast` tokenizer folder
    image_tokenizer: Path  # a `dvla fit-image-tokenizer` folder
    out: Path  # the run folder
    config: Path | None = None  # run config YAML (None: configs/tiny.yaml)
    steps: int | None = None  # overrides train.steps
    prefix_mask: bool | None = None  # overrides train.prefix_mask
    resume: bool = False
    overwrite: bool = False
    device: str | None = None  # None: CUDA when available, else CPU


@dataclass
class TrainOutcome:
    out: Path
    steps: int
    first_loss: float | None
    last_loss: float | None
    samples: int
    device: str
    resumed_from: int = 0
    log: list[dict[str, Any]] = field(default_factory=list)


class RunExistsError(lerobot_io.OutputExistsError):
    pass


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; the last checkpoint is left as it was."""


class TrainStage:
    def __init__(self, config: TrainConfig, progress: Any = None, on_step: Callable[[int, float], None] | None = None):
        self.config = config
        self.progress = progress
        self.on_step = on_step  # called after every optimizer step with (step, loss)

    # -- preparing the run ------------------------------------------------------------------
    def _run_config(self, run: Path) -> RunConfig:
        """The YAML config (or, resuming, the run's own), with the command line's overrides."""
        config = self.config
        stored = None
        if config.resume and (run / CONFIG_FILE).is_file():
            stored = RunConfig.from_dict(json.loads((run / CONFIG_FILE).read_text())["config"], str(run / CONFIG_FILE))
        run_config = load_config(config.config) if config.config or stored is None else RunConfig.from_dict(stored.as_dict())
        if config.prefix_mask is not None:
            run_config.train.prefix_mask = config.prefix_mask
        if stored is not None:
            run_config.train.steps = stored.train.steps
            wanted, found = run_config.as_dict(), stored.as_dict()
            changed = sorted(f"{s}.{k}" for s in wanted for k in wanted[s] if wanted[s][k] != found[s][k])
            if changed:
                raise ValueError(f"cannot resume {run}: it was started with other settings ({', '.join(changed)}); start a new run")
        if config.steps is not None:
            run_config.train.steps = config.steps
        if run_config.train.steps < 1:
            raise ValueError(f"train.steps must be at least 1, got {run_config.train.steps}")
        return run_config

    def _prepare(self, run: Path, run_config: RunConfig) -> tuple[dict[str, Any], data_mod.Samples]:
        """Fit the tokenizers, plan the layout and encode the training samples; or read them back."""
        config = self.config
        if (run / CONFIG_FILE).is_file() and (run / SAMPLES_FILE).is_file():
            stored = json.loads((run / CONFIG_FILE).read_text())
            for key, given in (("dataset", config.dataset), ("fast", config.fast), ("image_tokenizer", config.image_tokenizer)):
                if stored[key] != str(Path(given).absolute()):
                    raise ValueError(f"cannot resume {run}: it was trained with {key} {stored[key]}, not {Path(given).absolute()}")
            stored["config"] = run_config.as_dict()
            return stored, data_mod.Samples.load(run / SAMPLES_FILE)

        from dvla_data.tokenizers.fast import FastActionTokenizer

        data = run_config.data
        root = lerobot_io.require_dataset(config.dataset)
        fast = FastActionTokenizer.load(config.fast)
        image = load_image_tokenizer(config.image_tokenizer)
        reader = FrameReader(root)
        columns = data_mod.read_columns(root, data, reader)
        coding = data_mod.ActionCoding.of(fast, columns, data)
        cameras = data_mod.observation_cameras(root, data)
        sub_camera = data_mod.subgoal_camera(root, data) if data.subgoal else None
        train_episodes, heldout = data_mod.split_episodes(list(columns.episode_start), data.holdout, run_config.train.seed)
        rows = data_mod.sample_rows(columns, train_episodes, data.frame_stride)
        tokenizers = data_mod.fit_text_and_state(columns, rows, image, fast, data)
        layout = data_mod.plan_layout(columns, rows, tokenizers, coding, cameras, data)
        samples = data_mod.encode_samples(columns, rows, reader, tokenizers, layout, coding, sub_camera, self.progress)
        vocab = tokenizers.vocabulary()

        tokenizers.save(run / "tokenizers", Path(config.image_tokenizer), Path(config.fast))
        samples.save(run / SAMPLES_FILE)
        model = ModelConfig(vocab_size=vocab.size, max_len=layout.length, **asdict(run_config.model))
        record = {
            "made_by": "dvla train",
            "dataset": str(root),
            "fast": str(Path(config.fast).absolute()),
            "image_tokenizer": str(Path(config.image_tokenizer).absolute()),
            "config": run_config.as_dict(),
            "model": asdict(model),
            "layout": layout.as_dict(),
            "action_coding": {"relative_dims": list(coding.relative_dims)},
            "vocabulary": vocab.as_dict(),
            "subgoal_camera": sub_camera,
            "action_names": lerobot_io.read_info(root)["features"][data.action_feature].get("names"),
            "image_shape": list(lerobot_io.read_info(root)["features"][cameras[0]]["shape"]),
            "split": {"train_episodes": train_episodes, "heldout_episodes": heldout},
            "samples": int(len(rows)),
            "cut_samples": samples.cut,
        }
        lerobot_io.write_json_atomic(run / CONFIG_FILE, record)
        return record, samples

    # -- training -----------------------------------------------------------------------------
    def run(self) -> TrainOutcome:
        config = self.config
        run = Path(config.out).absolute()
        if config.overwrite and config.resume:
            raise ValueError("--overwrite and --resume exclude each other")
        if run.exists() and not config.resume:
            if not config.overwrite:
                raise RunExistsError(f"{run} already exists: pass --resume to continue it or --overwrite to start over")
            shutil.rmtree(run)
        run.mkdir(parents=True, exist_ok=True)
        run_config = self._run_config(run)
        record, samples = self._prepare(run, run_config)
        lerobot_io.write_json_atomic(run / CONFIG_FILE, record)  # steps may have been extended
        train = run_config.train
        layout = Layout.from_dict(record["layout"])
        device = pick_device(config.device)

        torch.manual_seed(train.seed)
        model = DiffusionTransformer(ModelConfig(**record["model"])).to(device)
        optimizer = _optimizer(model, train.lr, train.weight_decay, device)
        generator = torch.Generator().manual_seed(train.seed)  # batches and masks: the same on any device
        step, window = 0, {"sum": 0.0, "count": 0}
        if config.resume and (checkpoint_dir(run) / STATE_FILE).is_file():
            step, window = _load_checkpoint(checkpoint_dir(run), model, optimizer, generator, device)
        resumed_from = step
        log = _read_log(run / LOG_FILE, upto=step)
        _write_log(run / LOG_FILE, log)  # lines past the checkpoint came from an interrupted run

        tokens = torch.from_numpy(samples.tokens).to(device)
        maskable = torch.from_numpy(layout.maskable()).to(device)
        slots = slot_vocab(layout, _vocab(record), device)
        mask = prefix_attention_mask(layout.prefix_len, layout.length, device) if train.prefix_mask else None
        bar = self.progress.add_task("training", total=train.steps, completed=step, loss=None) if self.progress is not None else None
        started = time.perf_counter()
        model.train()
        while step < train.steps:
            for group in optimizer.param_groups:
                group["lr"] = _learning_rate(step, train)
            batch = torch.randint(len(tokens), (min(train.batch_size, len(tokens)),), generator=generator).to(device)
            loss = diffusion_loss(model, tokens[batch], maskable, slots, generator, mask)
            value = loss.item()
            if not math.isfinite(value):
                raise TrainingDiverged(f"the loss became {value} at step {step + 1}; lower train.lr (the checkpoint in {run} is from before)")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), train.grad_clip)
            optimizer.step()
            step += 1
            window["sum"] += value
            window["count"] += 1
            if step == 1 or step % train.log_every == 0 or step == train.steps:
                line = {"step": step, "loss": round(window["sum"] / window["count"], 6), "lr": optimizer.param_groups[0]["lr"],
                        "seconds": round(time.perf_counter() - started, 3)}
                log.append(line)
                _append_log(run / LOG_FILE, line)
                window = {"sum": 0.0, "count": 0}
                if bar is not None:
                    self.progress.update(bar, loss=line["loss"])
            if step % train.checkpoint_every == 0 or step == train.steps:
                _save_checkpoint(run, model, optimizer, generator, step, window)
            if bar is not None:
                self.progress.update(bar, completed=step)
            if self.on_step is not None:
                self.on_step(step, value)
        return TrainOutcome(
            out=run,
            steps=step,
            first_loss=log[0]["loss"] if log else None,
            last_loss=log[-1]["loss"] if log else None,
            samples=len(tokens),
            device=str(device),
            resumed_from=resumed_from,
            log=log,
        )


def _vocab(record: dict[str, Any]):
    from dvla_data.train.vocab import Vocabulary

    return Vocabulary(**record["vocabulary"]["sizes"])


def _optimizer(model: torch.nn.Module, lr: float, weight_decay: float, device: torch.device) -> torch.optim.AdamW:
    # Weight decay on matrices only, as nanoGPT (not on biases, norms; embeddings are matrices).
    decay = [p for p in model.parameters() if p.dim() >= 2]
    other = [p for p in model.parameters() if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": other, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=lr, betas=(0.9, 0.95), fused=device.type == "cuda")


def _learning_rate(step: int, train) -> float:
    """Linear warm-up, then cosine decay to min_lr at the last step."""
    if step < train.warmup_steps:
        return train.lr * (step + 1) / train.warmup_steps
    progress = (step - train.warmup_steps) / max(1, train.steps - train.warmup_steps)
    return train.min_lr + 0.5 * (1 + math.cos(math.pi * min(1.0, progress))) * (train.lr - train.min_lr)


# -- checkpoints ------------------------------------------------------------------------------
def _save_checkpoint(run: Path, model, optimizer, generator: torch.Generator, step: int, window: dict) -> None:
    """Write the checkpoint beside the current one, then swap them (a crash leaves one whole)."""
    from safetensors.torch import save_file

    staging = run / (CHECKPOINT_DIR + ".tmp")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}, str(staging / MODEL_FILE))
    state = optimizer.state_dict()
    tensors = {"generator": generator.get_state(), "torch_rng": torch.get_rng_state()}
    for index, values in state["state"].items():
        for key, value in values.items():
            tensors[f"state.{index}.{key}"] = torch.as_tensor(value).detach().contiguous().cpu()
    save_file(tensors, str(staging / OPTIMIZER_FILE))
    lerobot_io.write_json_atomic(staging / STATE_FILE, {"step": step, "window": window, "param_groups": state["param_groups"]})
    current, previous = run / CHECKPOINT_DIR, run / PREVIOUS_CHECKPOINT_DIR
    shutil.rmtree(previous, ignore_errors=True)
    if current.exists():
        os.replace(current, previous)
    os.replace(staging, current)
    shutil.rmtree(previous, ignore_errors=True)


def _load_checkpoint(directory: Path, model, optimizer, generator: torch.Generator, device: torch.device) -> tuple[int, dict]:
    from safetensors.torch import load_file

    model.load_state_dict(load_file(str(directory / MODEL_FILE), device=str(device)))
    tensors = load_file(str(directory / OPTIMIZER_FILE))
    meta = json.loads((directory / STATE_FILE).read_text())
    state: dict[int, dict[str, torch.Tensor]] = {}
    for name, value in tensors.items():
        if name.startswith("state."):
            _, index, key = name.split(".", 2)
            state.setdefault(int(index), {})[key] = value  # load_state_dict moves them to the parameters' device
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    generator.set_state(tensors["generator"])
    torch.set_rng_state(tensors["torch_rng"])
    return int(meta["step"]), meta["window"]


def _read_log(path: Path, upto: int) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [line for line in lines if line["step"] <= upto]


def _write_log(path: Path, lines: list[dict[str, Any]]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(line) + "\n" for line in lines))
    os.replace(tmp, path)


def _append_log(path: Path, line: dict[str, Any]) -> None:
    with path.open("a") as handle:
        handle.write(json.dumps(line) + "\n")

