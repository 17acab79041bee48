"""As-of resampling of message streams onto a fixed-rate frame clock.

Each frame takes, from every stream, the latest message stamped at or before the frame time (never
a later one: no future leakage), if that message is at most the stream's `max_age` old; a frame
with a stale or missing stream is dropped. All integer nanoseconds, vectorised with
`np.searchsorted`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NS = 1_000_000_000
DEFAULT_MAX_AGE_PERIODS = 1.5  # max_age = 1.5 / stream rate


@dataclass(frozen=True)
class Stream:
    """One stream's message stamps (ns, in the order they were read) and staleness limit."""

    name: str
    stamps: np.ndarray
    max_age_ns: int


@dataclass(frozen=True)
class Selection:
    """Per frame, for one stream: the chosen message (position in read order, -1 if none yet),
    its age at the frame time (ns), and whether it is fresh enough."""

    index: np.ndarray
    age_ns: np.ndarray
    fresh: np.ndarray


def estimate_rate(stamps: np.ndarray) -> float | None:
    """Messages per second: the inverse of the median interval (robust to drops and jitter);
    None with fewer than two distinct stamps."""
    intervals = np.diff(np.sort(np.asarray(stamps, np.int64)))
    intervals = intervals[intervals > 0]
    if intervals.size == 0:
        return None
    return NS / float(np.median(intervals))


def default_max_age_ns(rate: float) -> int:
    return int(round(DEFAULT_MAX_AGE_PERIODS * NS / rate))


def frame_clock(streams: list[Stream], fps: int) -> np.ndarray:
    """Frame times at `fps` from the first time every stream has a message to the last time
    every stream still has one (empty if they never overlap)."""
    start = max(int(s.stamps.min()) for s in streams)
    end = min(int(s.stamps.max()) for s in streams)
    if end < start:
        return np.zeros(0, np.int64)
    count = (end - start) * fps // NS + 1
    return start + (np.arange(count, dtype=np.int64) * NS) // fps


def as_of(stream: Stream, times: np.ndarray) -> Selection:
    order = np.argsort(stream.stamps, kind="stable")  # equal stamps: the later-read one wins
    sorted_stamps = stream.stamps[order]
    position = np.searchsorted(sorted_stamps, times, side="right") - 1
    has = position >= 0
    index = np.where(has, order[np.maximum(position, 0)], -1)
    age = np.where(has, times - sorted_stamps[np.maximum(position, 0)], np.iinfo(np.int64).max)
    return Selection(index=index, age_ns=age, fresh=has & (age <= stream.max_age_ns))
