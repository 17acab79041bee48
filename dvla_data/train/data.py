"""From a dataset to token sequences: read the columns, fit the text and state tokenizers, and
encode every sample (one frame) into the fixed layout of `sequence.Layout`.

Vectors and strings come straight from the parquet files (`lerobot_io.read_columns`); camera
frames are decoded by lerobot, and only the frames a sample needs (its own and its subgoal).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvla_data import lerobot_io
from dvla_data.train.config import DataSection
from dvla_data.train.image_tokenizer import FrameReader, ImageTokenizer, load_image_tokenizer, video_features
from dvla_data.train.sequence import Layout
from dvla_data.train.vocab import StateBinner, TextTokenizer, Vocabulary

SUBGOAL_INDEX, REASONING = "subgoal_index", "reasoning"
ENCODE_BATCH = 64  # frames per image-tokenizer call


class DatasetInputError(ValueError):
    """The dataset lacks what the run config asks for; the message names dataset and feature."""


@dataclass
class Columns:
    """One dataset's per-frame columns, in dataset order, plus where each episode starts."""

    root: Path
    episode: np.ndarray
    frame: np.ndarray
    state: np.ndarray
    action: np.ndarray
    instruction: np.ndarray  # str per frame
    reasoning: np.ndarray | None  # str per frame
    subgoal_index: np.ndarray | None  # frame index within the episode
    episode_start: dict[int, int]
    episode_length: dict[int, int]

    def row(self, episode: int, frame: int) -> int:
        return self.episode_start[episode] + int(frame)

    def action_chunk(self, row: int, horizon: int) -> np.ndarray:
        """The `horizon` actions from `row` on, the episode's last action repeated past its end."""
        episode = int(self.episode[row])
        last = self.episode_start[episode] + self.episode_length[episode] - 1
        return self.action[np.minimum(row + np.arange(horizon), last)]


def read_columns(root: Path, data: DataSection, reader: FrameReader) -> Columns:
    root = Path(root)
    features = lerobot_io.read_info(root)["features"]
    wanted = [data.state_feature, data.action_feature, "task_index"]
    for needed, flag, stage in ((SUBGOAL_INDEX, data.subgoal, "dvla-data subgoals"), (REASONING, data.reasoning, "dvla-data annotate")):
        if flag:
            if needed not in features:
                key = "subgoal" if needed == SUBGOAL_INDEX else "reasoning"
                raise DatasetInputError(f"{root}: no '{needed}' feature; run `{stage}` on the dataset first, or set data.{key}: false in the config")
            wanted.append(needed)
    missing = [name for name in wanted if name not in features]
    if missing:
        raise DatasetInputError(f"{root}: no feature {', '.join(map(repr, missing))}; the dataset has {', '.join(sorted(features))}")
    columns = lerobot_io.read_columns(root, wanted)
    tasks = reader.dataset.meta.tasks  # a DataFrame indexed by task string
    task_of = {int(i): str(task) for task, i in zip(tasks.index, tasks["task_index"])}
    episode, frame = columns["episode_index"].astype(np.int64), columns["frame_index"].astype(np.int64)
    starts, lengths = {}, {}
    for e in np.unique(episode).tolist():
        rows = np.flatnonzero(episode == e)
        if not np.array_equal(frame[rows], np.arange(len(rows))) or not np.array_equal(rows, rows[0] + np.arange(len(rows))):
            raise DatasetInputError(f"{root}: episode {e} is not one contiguous run of frames 0..{len(rows) - 1}")
        starts[e], lengths[e] = int(rows[0]), len(rows)
    state = np.asarray(columns[data.state_feature], dtype=np.float64)
    action = np.asarray(columns[data.action_feature], dtype=np.float64)
    for name, values in ((data.state_feature, state), (data.action_feature, action)):
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise DatasetInputError(f"{root}: '{name}' is not finite at episode {episode[row]}, frame {frame[row]}")
    return Columns(
        root=root,
        episode=episode,
        frame=frame,
        state=state.reshape(len(state), -1),
        action=action.reshape(len(action), -1),
        instruction=np.asarray([task_of[int(i)] for i in np.ravel(columns["task_index"])], dtype=object),
        reasoning=columns[REASONING] if data.reasoning else None,
        subgoal_index=np.ravel(columns[SUBGOAL_INDEX]).astype(np.int64) if data.subgoal else None,
        episode_start=starts,
        episode_length=lengths,
    )


def split_episodes(episodes: list[int], holdout: float, seed: int) -> tuple[list[int], list[int]]:
    """(training, held-out) episodes: a seeded share held out, at least one when asked for any,
    never all."""
    episodes = sorted(episodes)
    count = 0 if holdout <= 0 or len(episodes) < 2 else min(len(episodes) - 1, max(1, round(holdout * len(episodes))))
    order = np.random.default_rng(seed).permutation(len(episodes))
    held = sorted(episodes[i] for i in order[:count])
    return [e for e in episodes if e not in held], held


def sample_rows(columns: Columns, episodes: list[int], stride: int) -> np.ndarray:
    return np.concatenate([columns.episode_start[e] + np.arange(0, columns.episode_length[e], stride) for e in episodes]).astype(np.int64)


def observation_cameras(root: Path, data: DataSection) -> list[str]:
    known = video_features(root)
    cameras = list(data.cameras) if data.cameras is not None else known
    unknown = [c for c in cameras if c not in known]
    if unknown:
        raise DatasetInputError(f"{root}: no camera {', '.join(map(repr, unknown))}; the dataset has {', '.join(known)}")
    return cameras


def subgoal_camera(root: Path, data: DataSection) -> str:
    if data.subgoal_camera:
        return data.subgoal_camera
    try:
        return lerobot_io.read_meta_json(root, "subgoals")["camera"]
    except (FileNotFoundError, KeyError):
        return observation_cameras(root, data)[0]


# -- tokenizers ---------------------------------------------------------------------------------
@dataclass
class Tokenizers:
    text: TextTokenizer
    state: StateBinner
    image: ImageTokenizer
    fast: Any  # dvla_data.tokenizers.fast.FastActionTokenizer

    def vocabulary(self) -> Vocabulary:
        return Vocabulary(text=self.text.vocab_size, state=self.state.bins, image=self.image.vocab_size, action=self.fast.vocab_size)

    def save(self, directory: Path, image_dir: Path, fast_dir: Path) -> None:
        """Into `directory`: text.json, state_bins.json and copies of the image and FAST tokenizer folders."""
        directory.mkdir(parents=True, exist_ok=True)
        self.text.save(directory / "text.json")
        self.state.save(directory / "state_bins.json")
        for source, name in ((image_dir, "image"), (fast_dir, "fast")):
            shutil.rmtree(directory / name, ignore_errors=True)
            shutil.copytree(source, directory / name)

    @classmethod
    def load(cls, directory: Path) -> "Tokenizers":
        from dvla_data.tokenizers.fast import FastActionTokenizer

        directory = Path(directory)
        return cls(
            text=TextTokenizer.load(directory / "text.json"),
            state=StateBinner.load(directory / "state_bins.json"),
            image=load_image_tokenizer(directory / "image"),
            fast=FastActionTokenizer.load(directory / "fast"),
        )


def fit_text_and_state(columns: Columns, rows: np.ndarray, image: ImageTokenizer, fast: Any, data: DataSection) -> Tokenizers:
    texts = sorted(set(columns.instruction[rows].tolist()))
    if columns.reasoning is not None:
        texts += sorted(set(columns.reasoning[rows].tolist()))
    text = TextTokenizer.fit(texts, data.text_vocab_size)
    state = StateBinner.fit(columns.state[rows], data.state_bins)
    return Tokenizers(text=text, state=state, image=image, fast=fast)


@dataclass(frozen=True)
class ActionCoding:
    """What the FAST tokenizer encodes: every action dimension, those in `relative_dims` minus the
    chunk's first state (`dvla-data fit-fast --relative-dims`)."""

    relative_dims: tuple[int, ...] = ()

    @classmethod
    def of(cls, fast: Any, columns: Columns, data: DataSection) -> "ActionCoding":
        fitting = getattr(fast, "fitting", None) or {}
        dims, action_dim = fitting.get("dims"), columns.action.shape[1]
        if fast.action_dim != action_dim or (dims is not None and list(dims) != list(range(action_dim))):
            raise DatasetInputError(
                f"{columns.root}: '{data.action_feature}' has {action_dim} dimensions but the FAST tokenizer encodes "
                f"{fast.action_dim} (dims {dims}); a policy must predict every dimension: fit it without --dims "
                "(`dvla-data fit-fast DATASET --out DIR`)"
            )
        relative = tuple(int(i) for i in fitting.get("relative_dims") or ())
        if relative and fitting.get("state_feature") not in (None, data.state_feature):
            raise DatasetInputError(
                f"the FAST tokenizer's relative dimensions are relative to {fitting['state_feature']!r}, "
                f"but the run's state is {data.state_feature!r} (data.state_feature)"
            )
        return cls(relative)

    def to_encoded(self, chunks: np.ndarray, first_states: np.ndarray) -> np.ndarray:
        encoded = np.array(chunks, dtype=np.float64)
        for i in self.relative_dims:
            encoded[:, :, i] -= np.asarray(first_states)[:, i, None]
        return encoded

    def to_actions(self, encoded: np.ndarray, first_states: np.ndarray) -> np.ndarray:
        actions = np.array(encoded, dtype=np.float64)
        for i in self.relative_dims:
            actions[:, :, i] += np.asarray(first_states)[:, i, None]
        return actions


def plan_layout(columns: Columns, rows: np.ndarray, tokenizers: Tokenizers, coding: ActionCoding, cameras: list[str], data: DataSection) -> Layout:
    """Segment lengths from the training samples, capped by the config."""
    instruction = max(len(tokenizers.text.encode(t)) for t in set(columns.instruction[rows].tolist()))
    reasoning = 0
    if columns.reasoning is not None:
        reasoning = max(1, max(len(tokenizers.text.encode(t)) for t in set(columns.reasoning[rows].tolist())))
    chunks = np.stack([columns.action_chunk(r, tokenizers.fast.time_horizon) for r in rows])
    actions = max(len(ids) for ids in tokenizers.fast.encode(coding.to_encoded(chunks, columns.state[rows])))
    return Layout(
        cameras=tuple(cameras),
        image_tokens=tokenizers.image.num_tokens,
        instruction_len=min(instruction, data.max_instruction_tokens),
        state_dim=columns.state.shape[1],
        subgoal=columns.subgoal_index is not None,
        reasoning_len=min(reasoning, data.max_reasoning_tokens),
        action_len=min(actions, data.max_action_tokens) + 2,
    )


# -- samples ------------------------------------------------------------------------------------
@dataclass
class Samples:
    tokens: np.ndarray  # [N, layout.length] the target sequences
    rows: np.ndarray  # dataset row of each sample
    episode: np.ndarray
    frame: np.ndarray
    action_chunks: np.ndarray  # [N, horizon, dim] ground truth in original units
    states: np.ndarray  # [N, state dim] each sample's state (relative action dimensions start from it)
    reasoning: list[str]
    cut: int  # samples whose reasoning or action tokens did not fit their slot

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, tokens=self.tokens, rows=self.rows, episode=self.episode, frame=self.frame,
                 action_chunks=self.action_chunks, states=self.states, reasoning=np.asarray(self.reasoning, dtype=str), cut=self.cut)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> "Samples":
        with np.load(path) as z:
            return cls(tokens=z["tokens"], rows=z["rows"], episode=z["episode"], frame=z["frame"],
                       action_chunks=z["action_chunks"], states=z["states"], reasoning=z["reasoning"].tolist(), cut=int(z["cut"]))


def encode_samples(
    columns: Columns,
    rows: np.ndarray,
    reader: FrameReader,
    tokenizers: Tokenizers,
    layout: Layout,
    coding: ActionCoding,
    sub_camera: str | None,
    progress: Any = None,
) -> Samples:
    vocab = tokenizers.vocabulary()
    subgoal_rows = (
        np.asarray([columns.row(int(columns.episode[r]), int(columns.subgoal_index[r])) for r in rows]) if layout.subgoal else np.zeros(0, np.int64)
    )
    image_tokens = encode_frames(reader, tokenizers.image, rows, list(layout.cameras), progress, "tokenizing frames")
    subgoal_tokens = encode_frames(reader, tokenizers.image, subgoal_rows, [sub_camera], progress, "tokenizing subgoals") if layout.subgoal else {}
    chunks = np.stack([columns.action_chunk(r, tokenizers.fast.time_horizon) for r in rows])
    action_ids = tokenizers.fast.encode(coding.to_encoded(chunks, columns.state[rows]))
    state_bins = tokenizers.state.encode(columns.state[rows])
    tokens, cut, reasoning = [], 0, []
    for i, row in enumerate(rows):
        instruction = tokenizers.text.encode(columns.instruction[row])
        prefix = layout.prefix(vocab, [image_tokens[int(row)][c] for c in layout.cameras], instruction, state_bins[i])
        text = columns.reasoning[row] if columns.reasoning is not None else ""
        reasoning.append(text)
        subgoal = subgoal_tokens[int(subgoal_rows[i])][sub_camera] if layout.subgoal else None
        response, was_cut = layout.response(vocab, subgoal, tokenizers.text.encode(text) if layout.reasoning_len else [], action_ids[i])
        cut += was_cut
        tokens.append(np.concatenate([prefix, response]))
    return Samples(
        tokens=np.stack(tokens),
        rows=np.asarray(rows, dtype=np.int64),
        episode=columns.episode[rows],
        frame=columns.frame[rows],
        action_chunks=chunks,
        states=columns.state[rows],
        reasoning=reasoning,
        cut=cut,
    )


def encode_frames(reader: FrameReader, tokenizer: ImageTokenizer, rows: np.ndarray, cameras: list[str], progress: Any, label: str) -> dict[int, dict[str, np.ndarray]]:
    """Image tokens of the given cameras for each distinct dataset row."""
    unique = np.unique(np.asarray(rows, dtype=np.int64)).tolist()
    bar = progress.add_task(label, total=len(unique)) if progress is not None else None
    out: dict[int, dict[str, np.ndarray]] = {}
    for first in range(0, len(unique), ENCODE_BATCH):
        batch = unique[first : first + ENCODE_BATCH]
        frames = [reader.frames(r, cameras) for r in batch]
        for camera in cameras:
            codes = tokenizer.encode(np.stack([f[camera] for f in frames]))
            for r, c in zip(batch, codes):
                out.setdefault(r, {})[camera] = c
        if bar is not None:
            progress.advance(bar, len(batch))
    return out
