"""Camera images for ingest's kept frames, streamed from a second pass over the recording.

The first pass (timestamps only) decides which message every kept frame takes from every
camera. This second pass reads the camera topics in log order, decodes just those messages in
a thread pool and hands the images out frame by frame while the LeRobot writer encodes: memory
holds a window of frames, not the recording, and decoding overlaps encoding. Any order of
stamps works, as the chosen messages are known before the pass starts.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from dvla_data.sources.bags import BagInputError, Recording
from dvla_data.sources.ros_messages import MessageFieldError

AHEAD_FRAMES = 32  # how far decoding may run ahead of the writer


class _Stopped(Exception):
    """The consumer went away: the second pass ends early."""


class StreamedImages:
    """Per-frame images of several cameras, each frame read once and in order.

    `cameras` maps a feature to (topic, decode); `chosen` maps it to the message index (per
    topic, in log order) every kept frame takes; `error` makes the error that names the file."""

    def __init__(
        self,
        recording: Recording,
        cameras: Mapping[str, tuple[str, Callable[[Any], np.ndarray]]],
        chosen: Mapping[str, np.ndarray],
        error: Callable[..., BagInputError],
        threads: int,
    ):
        self.recording = recording
        self.cameras = dict(cameras)
        self.error = error
        # per topic: message index -> [(feature, positions of the frames taking it)]
        self.needed: dict[str, dict[int, list[tuple[str, np.ndarray]]]] = {}
        for feature, indices in chosen.items():
            unique, inverse = np.unique(indices, return_inverse=True)
            order = np.argsort(inverse, kind="stable")
            groups = np.split(order, np.cumsum(np.bincount(inverse, minlength=unique.size))[:-1])
            topic = self.cameras[feature][0]
            for k, positions in zip(unique.tolist(), groups):
                self.needed.setdefault(topic, {}).setdefault(k, []).append((feature, positions))
        self.slots: dict[str, list[tuple[int, Future] | None]] = {f: [None] * len(indices) for f, indices in chosen.items()}
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="decode")
        self._lock = threading.Condition()
        self._consumed = -1  # the latest frame the writer has asked for
        self._starving = False  # the writer waits for a message the pass has not reached
        self._failure: BaseException | None = None
        self._finished = False
        self._stop = False
        self._reader = threading.Thread(target=self._read, name="camera-pass", daemon=True)
        self._reader.start()

    # producer: the second pass ------------------------------------------------------------
    def _read(self) -> None:
        try:
            remaining = sum(len(v) for v in self.needed.values())
            seen: dict[str, int] = {topic: 0 for topic in self.needed}
            if remaining:
                for topic, _, msg in self.recording.messages(list(self.needed)):
                    if self._stop:
                        raise _Stopped
                    k = seen[topic]
                    seen[topic] += 1
                    targets = self.needed[topic].pop(k, None)
                    if targets is None:
                        continue
                    self._wait_for_room(min(int(p[0]) for _, p in targets))
                    for feature, positions in targets:
                        future = self._pool.submit(self.cameras[feature][1], msg)
                        with self._lock:
                            for p in positions.tolist():
                                self.slots[feature][p] = (k, future)
                            self._lock.notify_all()
                    remaining -= 1
                    if remaining == 0:
                        break
            if remaining:
                raise self.error(f"{remaining} camera messages seen on the first pass were missing on the second")
        except _Stopped:
            pass
        except BaseException as err:  # noqa: BLE001 - handed to the writer's thread
            self._failure = err
        finally:
            with self._lock:
                self._finished = True
                self._lock.notify_all()

    def _wait_for_room(self, first_position: int) -> None:
        with self._lock:
            while first_position > self._consumed + AHEAD_FRAMES and not self._starving and not self._stop:
                self._lock.wait()
            if self._stop:
                raise _Stopped

    # consumer: the writer -----------------------------------------------------------------
    def image(self, feature: str, position: int) -> np.ndarray:
        slots = self.slots[feature]
        with self._lock:
            self._consumed = max(self._consumed, position)
            self._lock.notify_all()
            while slots[position] is None and not self._finished:
                self._starving = True
                self._lock.notify_all()
                self._lock.wait()
            self._starving = False
            entry = slots[position]
            slots[position] = None  # each frame is read once: nothing stays held behind the writer
        if entry is None:
            if self._failure is not None:
                raise self._failure
            raise RuntimeError(f"frame {position} of {feature} was already read (streamed images are read once, in order)")
        k, future = entry
        try:
            return future.result()
        except MessageFieldError as err:
            raise self.error(f"message {k}: {err.message}", self.cameras[feature][0], err.field) from None

    def episode(self, feature: str, start: int, stop: int) -> "EpisodeImages":
        return EpisodeImages(self, feature, start, stop)

    def close(self) -> None:
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        self._reader.join()
        self._pool.shutdown(wait=True, cancel_futures=True)


class EpisodeImages:
    """One camera's images for frames [start, stop) of a `StreamedImages`: a sequence whose
    items are read once, in order (what the dataset writer does)."""

    def __init__(self, stream: StreamedImages, feature: str, start: int, stop: int):
        self.stream, self.feature, self.start, self.stop = stream, feature, start, stop

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, i: int) -> np.ndarray:
        if not 0 <= i < len(self):
            raise IndexError(i)
        return self.stream.image(self.feature, self.start + i)
