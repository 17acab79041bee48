"""Labelers for `dvla-data annotate`: plugins behind one small interface (`Labeler`), chosen
by name. Built in: `openai` (any OpenAI-compatible server), `heuristic` (the robot's own
signals, offline), `replay` (an earlier run's annotations.jsonl); third-party labelers
register under the entry-point group `dvla_data.labelers` (see `registry`)."""

from dvla_data.labelers.base import (
    REPLY_SCHEMA,
    EpisodeSignals,
    InvalidReply,
    Labeler,
    LabelerError,
    LabelerOptions,
    SegmentRequest,
    segment_prompt,
)
from dvla_data.labelers.registry import ENTRY_POINT_GROUP, UnknownLabelerError, available_labelers, create_labeler

__all__ = [
    "ENTRY_POINT_GROUP",
    "REPLY_SCHEMA",
    "EpisodeSignals",
    "InvalidReply",
    "Labeler",
    "LabelerError",
    "LabelerOptions",
    "SegmentRequest",
    "UnknownLabelerError",
    "available_labelers",
    "create_labeler",
    "segment_prompt",
]
