"""Executors run a stage's independent jobs (shards); stages do not care which one runs them.

A job is a picklable callable's argument; results come back in completion order, and stages
put them back in job order themselves, so output never depends on the executor, the worker
count or retries. A job whose worker dies is retried (bounded); one that keeps failing comes
back as a `ShardFailure` for the stage to report, never as a partial result.

- `SerialExecutor`: one job after another in this process.
- `LocalExecutor`: spawned processes on this machine.
- `RayExecutor`: Ray tasks on a local or remote Ray cluster (`pip install dvla-data[ray]`).
  Shards write into the stage's staging folder, so on a multi-node cluster that folder must
  be on a filesystem every node sees.
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any

LOCAL, RAY = "local", "ray"


@dataclass(frozen=True)
class ShardFailure:
    """A job that failed for good: its worker died (or raised) on every attempt."""

    error: str
    attempts: int


def _share_cores(threads: int) -> None:
    # Share the cores between workers instead of every worker's renderer (Mesa llvmpipe) and
    # encoder claiming them all.
    for var in ("LP_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))


def _worker_init(threads: int) -> None:
    _share_cores(threads)
    # Simulator render contexts (EGL) raise noisy errors when garbage-collected after EGL has
    # shut down; a finished worker has nothing left to flush, so it leaves without that teardown.
    atexit.register(os._exit, 0)


def _threads_per_worker(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // workers)


class SerialExecutor:
    """Runs the jobs one after another in this process: for one worker, starting a process
    would only add its start-up and imports."""

    def run(self, fn: Callable[[Any], Any], jobs: Iterable[Any], poll: Callable[[], None] | None = None) -> Iterator[tuple[Any, Any]]:
        for job in jobs:
            yield job, fn(job)
            if poll is not None:
                poll()


def _call_marked(fn: Callable[[Any], Any], started: Path, job: Any) -> Any:
    started.touch()
    return fn(job)


@dataclass
class LocalExecutor:
    """Runs jobs in `workers` fresh processes on this machine (spawned: simulators and render
    contexts do not survive a fork). A dead worker breaks the whole process pool: the jobs that
    had started are charged an attempt, and all unfinished ones go to a new pool."""

    workers: int = 1
    max_retries: int = 2

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")

    @contextlib.contextmanager
    def progress_queue(self) -> Iterator[Any]:
        """A queue workers can report progress into."""
        manager = multiprocessing.get_context("spawn").Manager()
        try:
            yield manager.Queue()
        finally:
            manager.shutdown()

    def run(
        self, fn: Callable[[Any], Any], jobs: Iterable[Any], poll: Callable[[], None] | None = None
    ) -> Iterator[tuple[Any, Any]]:
        """Yield (job, result or ShardFailure) as jobs finish; `poll` runs between completions."""
        queue = list(enumerate(jobs))
        attempts = {i: 0 for i, _ in queue}
        context = multiprocessing.get_context("spawn")
        with tempfile.TemporaryDirectory(prefix="dvla-jobs-") as marks:
            started = lambda i: Path(marks) / f"{i}.started"  # noqa: E731
            while queue:
                workers = min(self.workers, len(queue))
                with ProcessPoolExecutor(
                    workers, mp_context=context, initializer=_worker_init, initargs=(_threads_per_worker(workers),)
                ) as pool:
                    pending = {pool.submit(_call_marked, fn, started(i), job): (i, job) for i, job in queue}
                    queue = []
                    while pending:
                        done, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                        if poll is not None:
                            poll()
                        for future in done:
                            i, job = pending.pop(future)
                            try:
                                result = future.result()
                            except BrokenProcessPool as err:
                                if started(i).exists():
                                    started(i).unlink()
                                    attempts[i] += 1
                                if attempts[i] <= self.max_retries:
                                    queue.append((i, job))
                                    continue
                                result = ShardFailure(f"worker process died: {err}", attempts[i])
                            yield job, result
                queue.sort(key=lambda item: item[0])
        if poll is not None:
            poll()


def _call_with_shared_cores(fn: Callable[[Any], Any], threads: int, job: Any) -> Any:
    _share_cores(threads)
    return fn(job)


@dataclass
class RayExecutor:
    """Runs jobs as Ray tasks. `address=None` starts a local Ray instance with `workers` CPUs;
    otherwise connects to the cluster at `address` ("auto", "ray://host:10001", "host:6379").
    Ray retries a task whose worker dies up to `max_retries` times."""

    address: str | None = None
    workers: int = 1
    max_retries: int = 2

    def _ray(self):
        try:
            import ray
        except ImportError as err:
            raise RuntimeError("the ray executor needs Ray: pip install 'dvla-data[ray]'") from err
        if not ray.is_initialized():
            options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if self.address is None:
                options["num_cpus"] = self.workers
            ray.init(address=self.address, **options)
        return ray

    @contextlib.contextmanager
    def progress_queue(self) -> Iterator[Any]:
        self._ray()
        from ray.util.queue import Queue

        queue = Queue()
        try:
            yield queue
        finally:
            queue.shutdown()

    def run(
        self, fn: Callable[[Any], Any], jobs: Iterable[Any], poll: Callable[[], None] | None = None
    ) -> Iterator[tuple[Any, Any]]:
        ray = self._ray()
        jobs = list(jobs)
        if not jobs:
            return
        cpus = int(ray.cluster_resources().get("CPU", self.workers))
        threads = _threads_per_worker(min(cpus, len(jobs)))
        task = ray.remote(num_cpus=1, max_retries=self.max_retries)(_call_with_shared_cores)
        pending = {task.remote(fn, threads, job): job for job in jobs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=0.2)
            if poll is not None:
                poll()
            for ref in done:
                job = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as err:
                    result = ShardFailure(f"{type(err).__name__}: {err}", self.max_retries + 1)
                yield job, result
        if poll is not None:
            poll()


def make_executor(kind: str = LOCAL, workers: int = 1, address: str | None = None, max_retries: int = 2):
    if kind == LOCAL:
        return LocalExecutor(workers=workers, max_retries=max_retries)
    if kind == RAY:
        return RayExecutor(address=address, workers=workers, max_retries=max_retries)
    raise ValueError(f"unknown executor {kind!r}: use {LOCAL} or {RAY}")
