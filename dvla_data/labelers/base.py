"""The labeler interface: one segment of an episode in, one validated reply out.

A labeler answers "which sub-task is the robot doing in this segment?" from the task
instruction, a few frames sampled from the segment, the segment's time span and the labels of
the segments before it. The annotate stage owns everything around that question (segmenting,
decoding frames, the cache, concurrency, validation of the reply against
`schemas/labeler_reply.schema.json`, retries of invalid replies); a labeler only answers it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

REPLY_SCHEMA = "labeler_reply"


class LabelerError(RuntimeError):
    """The labeler could not answer (server unreachable after retries, refused request,
    missing replay record): the segment is marked failed, not retried by the stage."""


class InvalidReply(LabelerError):
    """The labeler answered with something that is not a reply object (not JSON, no JSON
    object in the text): the stage retries, as for a reply that breaks the schema."""


@dataclass(frozen=True)
class EpisodeSignals:
    """The robot's own per-frame signals for one episode (non-video columns)."""

    fps: int
    length: int  # frames in the episode
    columns: dict[str, np.ndarray]  # feature name -> [frames, ...]; those the dataset has
    names: dict[str, list[str]]  # feature name -> its per-dimension names (may be empty)


@dataclass(frozen=True)
class SegmentRequest:
    """What a labeler is asked about one segment.

    Frames are indices within the episode; `end_frame` is exclusive. `images` are the
    sampled frames encoded as `image_mime` (empty for labelers that do not want images)."""

    episode_index: int
    segment_index: int
    segment_count: int
    task: str
    start_frame: int
    end_frame: int
    start_time: float
    end_time: float
    frame_indices: tuple[int, ...]
    frame_times: tuple[float, ...]
    previous_labels: tuple[str, ...]
    images: tuple[bytes, ...] = ()
    image_mime: str = "image/png"
    signals: EpisodeSignals | None = field(default=None, compare=False, repr=False)


@dataclass
class LabelerOptions:
    """Everything the command line can say to a labeler; each labeler takes what it needs."""

    base_url: str | None = None
    model: str | None = None
    api_key_env: str | None = None
    timeout_s: float = 60.0
    max_retries: int = 5  # transport retries (timeouts, 429, 5xx) per request
    backoff_s: float = 0.5  # first backoff; doubles per retry, with jitter
    max_backoff_s: float = 30.0
    replay_file: Path | None = None
    dataset: Path | None = None  # the dataset being annotated (replay's default file)
    extra: dict[str, Any] = field(default_factory=dict)  # for third-party labelers


class Labeler(ABC):
    """A plugin that labels segments. Subclasses set `name` and implement `label`.

    `label` is called from several threads at once (the stage's `--concurrency`), so it
    must be thread-safe. It returns the reply object (a dict the stage validates against
    `schemas/labeler_reply.schema.json`) or raises `InvalidReply` / `LabelerError`."""

    name: ClassVar[str]
    needs_images: ClassVar[bool] = True
    needs_signals: ClassVar[bool] = False
    # Replies worth keeping on disk: model calls cost time and money; a heuristic does not.
    cacheable: ClassVar[bool] = True

    @classmethod
    def from_options(cls, options: LabelerOptions) -> "Labeler":
        return cls()

    @property
    def model(self) -> str | None:
        """The model behind the labels, recorded with every annotation."""
        return None

    def settings(self) -> dict[str, Any]:
        """The settings that change the replies: part of the cache key and of the report."""
        return {}

    def prompt(self, request: SegmentRequest) -> str:
        """The text the labeler is asked (part of the cache key, with the image bytes)."""
        return segment_prompt(request)

    @property
    def requests_sent(self) -> int:
        """Requests sent to a model so far, retries included (0 for labelers without one)."""
        return 0

    @abstractmethod
    def label(self, request: SegmentRequest) -> dict[str, Any]:
        ...


SYSTEM_PROMPT = (
    "You annotate robot demonstration videos for training a vision-language-action policy. "
    "You are shown frames from one segment of a demonstration, in time order. Say which sub-task "
    "the robot is doing in this segment, as a short imperative phrase naming the objects "
    '(for example "pick up the alphabet soup" or "place the alphabet soup in the basket"). '
    'Reply with a JSON object only: {"subtask": "<phrase>"}.'
)


def segment_prompt(request: SegmentRequest) -> str:
    """The question about one segment, as text (images go alongside it)."""
    if request.previous_labels:
        previous = "\n".join(f"{i + 1}. {text}" for i, text in enumerate(request.previous_labels))
    else:
        previous = "none (this is the first segment)"
    times = ", ".join(f"{t:.2f} s" for t in request.frame_times)
    return (
        f"Task instruction: {request.task}\n"
        f"Segment {request.segment_index + 1} of {request.segment_count} of this episode, "
        f"from {request.start_time:.2f} s to {request.end_time:.2f} s.\n"
        f"Frames shown: {len(request.frame_times)}, at {times}.\n"
        f"Sub-tasks of the previous segments, in order:\n{previous}\n"
        "Which sub-task is the robot doing in this segment? "
        'Reply with JSON only: {"subtask": "<short imperative phrase>"}'
    )
