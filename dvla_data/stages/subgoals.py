"""`subgoals`: a subgoal frame for every frame of a dataset (the image-foresight target of dVLA).

For frame t of an episode an offset k is drawn uniformly from the integers in
[ceil(0.9 C), floor(1.1 C)] (at least 1), C being the action-chunk length, and the stage writes
two per-frame int64 features: `subgoal_index` = min(t + k, last frame), a frame index within the
episode, and `subgoal_offset` = subgoal_index - t (k, shortened at the episode's end). The camera
the subgoal images are meant to come from, C and the seed go to `meta/dvla/subgoals.json`.

Offsets are reproducible: each episode draws from its own generator seeded with (seed, the
episode's identity), so they depend neither on the episode order nor on the other episodes in
the dataset. The identity is the episode's source demo (task, raw file name, demo key) as
`regenerate` records it in `meta/dvla/episodes.json`; datasets without that record fall back
to the episode index (`episode_identity` in the report says which).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvla_data import lerobot_io
from dvla_data.reports import validate_report

DEFAULT_CAMERA = "observation.images.image"  # the top / agent view
SUBGOAL_INDEX, SUBGOAL_OFFSET = "subgoal_index", "subgoal_offset"
SOURCE_IDENTITY = "source demo (task, raw file name, demo key from meta/dvla/episodes.json)"
INDEX_IDENTITY = "episode index"


@dataclass(frozen=True)
class SubgoalConfig:
    dataset: Path
    chunk: int
    seed: int = 0
    camera: str | None = None  # None: DEFAULT_CAMERA
    out: Path | None = None  # None: update `dataset` in place, atomically
    overwrite: bool = False  # replace an existing `out`


@dataclass(frozen=True)
class SubgoalOutcome:
    out: Path
    report: dict[str, Any]


def offset_range(chunk: int) -> tuple[int, int]:
    """The integers k may take: [ceil(0.9 C), floor(1.1 C)], both at least 1 for C >= 1.
    Integer arithmetic, because 0.9 * 10 is 9.000000000000002 in floating point."""
    if chunk < 1:
        raise ValueError(f"the chunk length must be at least 1, got {chunk}")
    return -(-9 * chunk // 10), 11 * chunk // 10


def episode_rng(seed: int, identity: str) -> np.random.Generator:
    digest = hashlib.sha256(identity.encode()).digest()
    words = np.frombuffer(digest, dtype=np.uint32).tolist()
    return np.random.default_rng(np.random.SeedSequence([seed, *words]))


def drawn_offsets(length: int, chunk: int, seed: int, identity: str) -> np.ndarray:
    """The offset k drawn for each frame 0..length-1 of one episode, before the end clamp."""
    low, high = offset_range(chunk)
    return episode_rng(seed, identity).integers(low, high + 1, size=length)


def episode_identities(root: Path, episodes: list[int]) -> tuple[dict[int, str], str]:
    """Each episode's identity for seeding, and which kind of identity it is."""
    path = Path(root) / lerobot_io.DVLA_META_DIR / "episodes.json"
    if path.is_file():
        records = json.loads(path.read_text())
        sources = {
            r["episode_index"]: r
            for r in records
            if isinstance(r, dict) and {"episode_index", "source_file", "demo_key"} <= set(r)
        }
        if set(episodes) <= set(sources):
            identities = {
                e: json.dumps([sources[e].get("task"), Path(sources[e]["source_file"]).name, sources[e]["demo_key"]])
                for e in episodes
            }
            return identities, SOURCE_IDENTITY
    return {e: f"episode_index={e}" for e in episodes}, INDEX_IDENTITY


class SubgoalStage:
    def __init__(self, config: SubgoalConfig):
        self.config = config

    def run(self) -> SubgoalOutcome:
        config = self.config
        root = lerobot_io.require_dataset(config.dataset)
        if config.seed < 0:
            raise ValueError(f"the seed must be a non-negative integer, got {config.seed}")
        low, high = offset_range(config.chunk)
        camera = self._camera(root)

        columns = lerobot_io.read_columns(root, [])
        episode_of, frame_of = columns["episode_index"], columns["frame_index"]
        episodes, lengths = np.unique(episode_of, return_counts=True)
        identities, identity_kind = episode_identities(root, episodes.tolist())
        by_episode = np.lexsort((frame_of, episode_of))  # rows grouped by episode, in frame order
        subgoal_index = np.empty(len(frame_of), dtype=np.int64)
        clamped = 0
        for episode, length, rows in zip(episodes.tolist(), lengths.tolist(), np.split(by_episode, np.cumsum(lengths)[:-1])):
            frames = frame_of[rows]
            if not np.array_equal(frames, np.arange(length)):
                raise ValueError(f"{root}: episode {episode} has frame indices that are not 0..{length - 1}")
            wanted = frames + drawn_offsets(length, config.chunk, config.seed, identities[episode])
            subgoal_index[rows] = np.minimum(wanted, length - 1)
            clamped += int(np.sum(wanted > length - 1))
        subgoal_offset = subgoal_index - frame_of

        report = {
            "stage": "subgoals",
            "chunk": config.chunk,
            "seed": config.seed,
            "camera": camera,
            "offset_range": [low, high],
            "episode_identity": identity_kind,
            "features": {
                SUBGOAL_INDEX: "frame index within the episode of the frame's subgoal: min(t + k, last frame)",
                SUBGOAL_OFFSET: "subgoal_index - frame_index: the drawn k, shortened at the episode's end",
            },
            "episodes": len(episodes),
            "frames": len(frame_of),
            "clamped_frames": clamped,
            "offsets": {"min": int(subgoal_offset.min()), "max": int(subgoal_offset.max()), "mean": float(subgoal_offset.mean())},
        }
        validate_report(report, "subgoals_report")
        feature = lerobot_io.scalar_feature("int64")
        out = lerobot_io.add_frame_features(
            root,
            {SUBGOAL_INDEX: (subgoal_index, feature), SUBGOAL_OFFSET: (subgoal_offset, feature)},
            out=config.out,
            overwrite=config.overwrite,
            meta_files={"subgoals.json": json.dumps(report, indent=2) + "\n"},
        )
        return SubgoalOutcome(out=out, report=report)

    def _camera(self, root: Path) -> str:
        camera = self.config.camera or DEFAULT_CAMERA
        features = lerobot_io.read_info(root)["features"]
        cameras = sorted(k for k, f in features.items() if f["dtype"] in ("video", "image"))
        if camera not in cameras:
            raise ValueError(f"{root}: no camera {camera!r}; the dataset has {', '.join(cameras) or 'no cameras'} (choose one with --camera)")
        return camera

