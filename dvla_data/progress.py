"""Per-shard progress bars for stages whose shards run on an executor.

A shard reports `(index, "start", phase, total)`, `(index, "advance", n)` and `(index, "done")`
into `ShardProgress.queue`: the executor's queue when shards run in other processes, or a direct
call when they run in this one. The driver shows one bar per running shard and an overall bar.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from dvla_data.executors import SerialExecutor


class ShardProgress:
    def __init__(self, progress: Any, names: Mapping[int, str], done: int, executor: Any, overall: str):
        self.progress = progress  # a rich Progress, or None for no display
        self.names = dict(names)  # shard index -> what its bar is called
        self.done = done
        self.executor = executor
        self.overall_label = overall
        self.in_process = isinstance(executor, SerialExecutor)
        self.queue: Any = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> "ShardProgress":
        if self.progress is not None:
            self.overall = self.progress.add_task(self.overall_label, total=len(self.names), completed=self.done)
            self.bars: dict[int, Any] = {}
            if self.in_process:
                self.queue = _Direct(self.show)
            else:
                self.queue = self._stack.enter_context(self.executor.progress_queue())
        return self

    def drain(self) -> None:
        if self.queue is None or self.in_process:
            return
        while not self.queue.empty():
            self.show(self.queue.get())

    def show(self, message: tuple) -> None:
        if self.progress is None:
            return
        index, kind, *rest = message
        if kind == "start":
            phase, total = rest
            if index in self.bars:
                self.progress.remove_task(self.bars[index])
            self.bars[index] = self.progress.add_task(f"{self.names[index]} {phase}", total=total or None)
        elif kind == "advance" and index in self.bars:
            self.progress.advance(self.bars[index], rest[0])
        elif kind == "done":
            if index in self.bars:
                self.progress.remove_task(self.bars.pop(index))
            self.progress.advance(self.overall, 1)

    def __exit__(self, *exc: Any) -> None:
        if self.queue is not None and not self.in_process:
            self.drain()
        self._stack.close()


@dataclass
class _Direct:
    """A queue's `put` that shows the message at once (shards running in this process)."""

    show: Callable[[tuple], None]

    def put(self, message: tuple) -> None:
        self.show(message)
