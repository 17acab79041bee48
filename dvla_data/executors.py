"""Executors run a stage's independent jobs; stages do not care which one runs them.

A job is a picklable callable's argument; results come back in completion order, and stages
put them back in job order themselves, so output never depends on the executor or worker count.
"""

from __future__ import annotations

import atexit
import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any


def _worker_init(threads: int) -> None:
    # Share the cores between workers instead of every worker's renderer (Mesa llvmpipe) and
    # encoder claiming them all.
    for var in ("LP_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    # Simulator render contexts (EGL) raise noisy errors when garbage-collected after EGL has
    # shut down; a finished worker has nothing left to flush, so it leaves without that teardown.
    atexit.register(os._exit, 0)


@dataclass
class LocalExecutor:
    """Runs jobs in `workers` fresh processes on this machine (spawned: simulators and render
    contexts do not survive a fork)."""

    workers: int = 1

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")

    def run(
        self, fn: Callable[[Any], Any], jobs: Iterable[Any], poll: Callable[[], None] | None = None
    ) -> Iterator[tuple[Any, Any]]:
        """Yield (job, result) as jobs finish; `poll` runs between completions (progress)."""
        jobs = list(jobs)
        if not jobs:
            return
        context = multiprocessing.get_context("spawn")
        workers = min(self.workers, len(jobs))
        threads = max(1, (os.cpu_count() or 1) // workers)
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init, initargs=(threads,)) as pool:
            pending: dict[Future, Any] = {pool.submit(fn, job): job for job in jobs}
            while pending:
                done, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                if poll is not None:
                    poll()
                for future in done:
                    yield pending.pop(future), future.result()
            if poll is not None:
                poll()
