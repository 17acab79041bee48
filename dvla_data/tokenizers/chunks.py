"""Action chunks as windows over per-frame arrays.

A chunk is `horizon` consecutive actions of one episode. Windows are kept as start offsets into
the frame arrays and gathered a batch at a time, so a million overlapping chunks cost 8 bytes
each instead of `horizon x dim` floats.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class ChunkWindows:
    """Chunks `values[s : s + horizon] - offsets[s]` for every start `s` in `starts`.

    `offsets` holds, per frame, what a chunk starting there subtracts from all its actions
    (the state for relative dimensions, 0 elsewhere); None when no dimension is relative.
    """

    values: np.ndarray  # [frames, dim]
    starts: np.ndarray  # [chunks] int64 frame offsets
    horizon: int
    offsets: np.ndarray | None = None  # [frames, dim]

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def dim(self) -> int:
        return self.values.shape[1]

    def take(self, positions: np.ndarray | slice) -> np.ndarray:
        """The chunks at `positions` (indices into `starts`) as float64 [n, horizon, dim]."""
        starts = self.starts[positions]
        chunks = self.values[starts[:, None] + np.arange(self.horizon)].astype(np.float64)
        if self.offsets is not None:
            chunks -= self.offsets[starts][:, None, :]
        return chunks

    def batches(self, batch_size: int) -> Iterator[np.ndarray]:
        for first in range(0, len(self), batch_size):
            yield self.take(slice(first, first + batch_size))

    def subset(self, positions: np.ndarray) -> "ChunkWindows":
        return replace(self, starts=self.starts[positions])

    def sample(self, count: int | None, rng: np.random.Generator) -> "ChunkWindows":
        """At most `count` chunks drawn uniformly without replacement (kept in dataset order)."""
        if count is None or count >= len(self):
            return self
        return self.subset(np.sort(rng.choice(len(self), size=count, replace=False)))


def episode_bounds(episode_index: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(episode ids, first frame offset, length) of each episode in frames sorted by index."""
    change = np.flatnonzero(np.diff(episode_index)) + 1
    firsts = np.concatenate([[0], change]).astype(np.int64)
    lengths = np.diff(np.concatenate([firsts, [len(episode_index)]]))
    return episode_index[firsts], firsts, lengths


def window_starts(firsts: np.ndarray, lengths: np.ndarray, horizon: int, stride: int = 1) -> np.ndarray:
    """Start offsets of every window of `horizon` frames (every `stride`-th) inside the episodes
    given by their first frame offsets and lengths; episodes shorter than `horizon` give none."""
    counts = np.where(lengths >= horizon, (lengths - horizon) // stride + 1, 0)
    owner = np.repeat(np.arange(len(firsts)), counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return (firsts[owner] + within * stride).astype(np.int64)
