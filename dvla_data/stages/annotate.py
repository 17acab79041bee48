"""`annotate`: a textual sub-task ("reasoning") for every few seconds of every episode.

Each episode is cut into consecutive segments of `segment_seconds` (the last, shorter one is
kept). For each segment a labeler (see `dvla_data.labelers`) is asked for the sub-task, given
the instruction, `frames_per_segment` frames sampled from it, its time span and the labels of
the segments before it; the reply is validated against `schemas/labeler_reply.schema.json`
and retried while invalid, then the segment is failed (never guessed). Because a segment's
prompt holds the labels before it, segments of one episode are labeled in order and
`concurrency` episodes at a time.

Replies of model-backed labelers are cached on disk as they arrive (`dvla_data.labelers.cache`):
a re-run makes no model call and a killed run resumes. The dataset is written only when every
segment got a label (or with `allow_failed`), in one atomic step through
`lerobot_io.add_frame_features`, with:

- `reasoning`: per-frame string, the text of the frame's segment;
- `language_persistent`: lerobot's language column, one `subtask` row per segment at its start;
- `meta/dvla/annotations.jsonl` (one record per segment, `schemas/annotation_record.schema.json`)
  and `meta/dvla/annotate_report.json` (`schemas/annotate_report.schema.json`).
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np

from dvla_data import lerobot_io
from dvla_data.labelers import (
    REPLY_SCHEMA,
    EpisodeSignals,
    InvalidReply,
    Labeler,
    LabelerError,
    LabelerOptions,
    SegmentRequest,
    create_labeler,
)
from dvla_data.labelers.cache import CachedReply, LabelCache, cache_key, default_cache_dir
from dvla_data.reports import load_schema, validate_report

REASONING_FEATURE = "reasoning"
SIGNAL_FEATURES = ("action", "observation.state")
IMAGE_FORMATS = {"png": ("image/png", ".png"), "jpeg": ("image/jpeg", ".jpg")}
LABELED, FAILED = "labeled", "failed"
DECODE_THREADS = 2


@dataclass
class AnnotateConfig:
    dataset: Path
    labeler: str = "heuristic"
    segment_seconds: float = 3.0
    frames_per_segment: int = 4
    out: Path | None = None  # None: update `dataset` in place, atomically
    base_url: str | None = None
    model: str | None = None
    api_key_env: str | None = None
    concurrency: int = 4
    replay_file: Path | None = None
    camera: str | None = None  # None: the dataset's first camera (the top/agent view)
    image_format: str = "png"
    cache_dir: Path | None = None  # None: `<dataset>.dvla-cache/annotate` beside the dataset
    timeout_s: float = 60.0
    max_retries: int = 5  # transport retries per request (timeouts, 429, 5xx)
    backoff_s: float = 0.5
    reply_attempts: int = 3  # asks per segment while replies are invalid
    allow_failed: bool = False  # write the dataset even if segments failed (they get no label)
    overwrite: bool = False  # replace an existing `out`
    labeler_options: dict[str, Any] = field(default_factory=dict)  # for third-party labelers

    def labeler_config(self) -> LabelerOptions:
        return LabelerOptions(
            base_url=self.base_url,
            model=self.model,
            api_key_env=self.api_key_env,
            timeout_s=self.timeout_s,
            max_retries=self.max_retries,
            backoff_s=self.backoff_s,
            replay_file=self.replay_file,
            dataset=Path(self.dataset),
            extra=dict(self.labeler_options),
        )

    def check(self) -> None:
        if self.segment_seconds <= 0:
            raise ValueError(f"--segment-seconds must be > 0, got {self.segment_seconds}")
        if self.frames_per_segment < 1:
            raise ValueError(f"--frames-per-segment must be >= 1, got {self.frames_per_segment}")
        if self.concurrency < 1:
            raise ValueError(f"--concurrency must be >= 1, got {self.concurrency}")
        if self.reply_attempts < 1:
            raise ValueError(f"reply_attempts must be >= 1, got {self.reply_attempts}")
        if self.image_format not in IMAGE_FORMATS:
            raise ValueError(f"image format {self.image_format!r}: choose {' or '.join(IMAGE_FORMATS)}")


@dataclass(frozen=True)
class Segment:
    episode_index: int
    segment_index: int
    segment_count: int
    start_frame: int  # within the episode
    end_frame: int  # exclusive
    start_time: float
    end_time: float
    frame_indices: tuple[int, ...]  # sampled, within the episode
    frame_times: tuple[float, ...]


@dataclass(frozen=True)
class Episode:
    index: int
    task: str
    rows: np.ndarray  # positions of its frames in dataset order
    timestamps: np.ndarray
    segments: tuple[Segment, ...]
    signals: EpisodeSignals | None


def split_segments(episode_index: int, timestamps: np.ndarray, fps: int, segment_seconds: float, frames_per_segment: int) -> list[Segment]:
    """Consecutive segments of `segment_seconds` (in frames at `fps`); the last may be shorter."""
    length = len(timestamps)
    size = max(1, round(segment_seconds * fps))
    starts = list(range(0, length, size))
    segments = []
    for i, start in enumerate(starts):
        end = min(length, start + size)
        sampled = sorted({int(round(x)) for x in np.linspace(start, end - 1, min(frames_per_segment, end - start))})
        segments.append(
            Segment(
                episode_index=episode_index,
                segment_index=i,
                segment_count=len(starts),
                start_frame=start,
                end_frame=end,
                start_time=round(float(timestamps[start]), 6),
                end_time=round(float(timestamps[end - 1]) + 1.0 / fps, 6),
                frame_indices=tuple(sampled),
                frame_times=tuple(round(float(timestamps[j]), 6) for j in sampled),
            )
        )
    return segments


@dataclass
class AnnotateOutcome:
    out: Path | None  # None when nothing was written (failed segments)
    report: dict[str, Any]
    annotations: list[dict[str, Any]]

    @property
    def ok(self) -> bool:
        return self.out is not None and self.report["totals"]["failed"] == 0


class AnnotateStage:
    """A LeRobot dataset -> the same dataset with `reasoning` and `language_persistent`."""

    name = "annotate"

    def __init__(self, config: AnnotateConfig, labeler: Labeler | None = None):
        self.config = config
        self._labeler = labeler

    def run(self, progress: Any = None) -> AnnotateOutcome:
        config = self.config
        config.check()
        started = time.perf_counter()
        root = lerobot_io.require_dataset(config.dataset)
        out = Path(config.out).absolute() if config.out is not None else root
        if out != root and out.exists() and not config.overwrite:
            raise lerobot_io.OutputExistsError(f"{out} already exists: choose another --out or update the dataset in place")
        labeler = self._labeler or create_labeler(config.labeler, config.labeler_config())
        info = lerobot_io.read_info(root)
        camera = self._camera(root, info) if labeler.needs_images else None
        episodes = self._episodes(root, info, labeler)
        cache = LabelCache(config.cache_dir or default_cache_dir(root)) if labeler.cacheable else None
        frames = _FrameSource(root, camera, config.image_format, episodes, ahead=2 * config.concurrency) if camera else None

        total = sum(len(e.segments) for e in episodes)
        bar = progress.add_task(f"annotate ({config.labeler})", total=total) if progress is not None else None
        on_segment = (lambda: progress.advance(bar, 1)) if progress is not None else (lambda: None)
        worker = _EpisodeLabeler(labeler, episodes, cache, frames, config.reply_attempts, on_segment)
        labeling_started = time.perf_counter()
        with _one_torch_thread():
            pool = ThreadPoolExecutor(max_workers=config.concurrency, thread_name_prefix="annotate")
            try:
                results = list(pool.map(worker.label_episode, range(len(episodes))))
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)  # cached replies stay for the re-run
                raise
            finally:
                if frames is not None:
                    frames.close()
            pool.shutdown()
        labeling_seconds = time.perf_counter() - labeling_started
        annotations = [record for records in results for record in records]
        for record in annotations:
            validate_report(record, "annotation_record")

        report = build_report(config, root, out, labeler, camera, episodes, annotations, worker, labeling_seconds)
        failed = report["totals"]["failed"]
        writes = failed == 0 or config.allow_failed
        report["out"] = str(out) if writes else None
        report["seconds"] = round(time.perf_counter() - started, 3)  # up to the write
        validate_report(report, "annotate_report")
        written = self._write(root, out, info, episodes, annotations, report) if writes else None
        return AnnotateOutcome(out=written, report=report, annotations=annotations)

    def _camera(self, root: Path, info: dict[str, Any]) -> str:
        cameras = [k for k, f in info["features"].items() if f["dtype"] == "video"]
        if not cameras:
            raise ValueError(f"{root}: the dataset has no camera (video feature) to show the labeler")
        camera = self.config.camera or cameras[0]
        if camera not in cameras:
            raise ValueError(f"{root}: no camera {camera!r}; the dataset has {', '.join(cameras)}")
        return camera

    def _episodes(self, root: Path, info: dict[str, Any], labeler: Labeler) -> list[Episode]:
        import pyarrow.parquet as pq

        fps = int(info["fps"])
        features = info["features"]
        signal_names = [k for k in SIGNAL_FEATURES if k in features] if labeler.needs_signals else []
        columns = lerobot_io.read_columns(root, ["timestamp", "task_index", *signal_names])
        tasks = {row["task_index"]: row["task"] for row in pq.read_table(root / "meta" / "tasks.parquet").to_pylist()}
        episode_of_row = columns["episode_index"]
        episodes = []
        for index in np.unique(episode_of_row).tolist():
            rows = np.flatnonzero(episode_of_row == index)
            rows = rows[np.argsort(columns["frame_index"][rows], kind="stable")]
            task_index = int(columns["task_index"][rows[0]])
            if task_index not in tasks:
                raise ValueError(f"{root}: episode {index} has task_index {task_index}, which meta/tasks.parquet does not list")
            timestamps = np.asarray(columns["timestamp"][rows], dtype=np.float64).reshape(-1)
            signals = None
            if labeler.needs_signals:
                signals = EpisodeSignals(
                    fps=fps,
                    length=len(rows),
                    columns={k: columns[k][rows] for k in signal_names},
                    names={k: list(features[k].get("names") or []) for k in signal_names},
                )
            segments = split_segments(index, timestamps, fps, self.config.segment_seconds, self.config.frames_per_segment)
            episodes.append(Episode(index, tasks[task_index], rows, timestamps, tuple(segments), signals))
        return episodes

    def _write(self, root: Path, out: Path, info: dict[str, Any], episodes: list[Episode], annotations: list[dict[str, Any]], report: dict[str, Any]) -> Path:
        reasoning = np.full(int(info["total_frames"]), "", dtype=object)
        language: dict[int, list[dict[str, Any]]] = {e.index: [] for e in episodes}
        by_episode = {e.index: e for e in episodes}
        for record in annotations:
            if record["status"] != LABELED:
                continue
            episode = by_episode[record["episode_index"]]
            reasoning[episode.rows[record["start_frame"] : record["end_frame"]]] = record["text"]
            language[episode.index].append(
                {"role": "assistant", "content": record["text"], "style": "subtask", "timestamp": record["start_time"], "camera": None, "tool_calls": None}
            )
        lines = "".join(json.dumps(record, sort_keys=False) + "\n" for record in annotations)
        return lerobot_io.add_frame_features(
            root,
            {REASONING_FEATURE: (reasoning, {"dtype": "string", "shape": (1,), "names": None})},
            out=None if out == root else out,
            language_persistent=language,
            meta_files={"annotations.jsonl": lines, "annotate_report.json": json.dumps(report, indent=2) + "\n"},
            overwrite=self.config.overwrite,
        )


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    """lerobot's decoder hands back frames through small torch ops; with torch's own thread
    pool under our worker threads they contend for the cores (7x slower decoding measured on
    2 busy cores). Our threads are the parallelism here."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


class _FrameSource:
    """The sampled frames of each episode, decoded from the dataset's video with lerobot and
    encoded for the request: one decoding pass per episode, done by a few decoding threads up
    to `ahead` episodes before the labeling threads need them, so decoding overlaps the wait
    for replies (and memory holds only that window)."""

    def __init__(self, root: Path, camera: str, image_format: str, episodes: list[Episode], ahead: int):
        self.dataset = lerobot_io.load_dataset(root)
        self.camera = camera
        self.mime, self._extension = IMAGE_FORMATS[image_format]
        self.episodes = episodes
        self.ahead = ahead
        self._pool = ThreadPoolExecutor(max_workers=DECODE_THREADS, thread_name_prefix="decode")
        self._pending: dict[int, Future] = {}
        self._submitted = 0
        self._lock = threading.Lock()

    def take(self, position: int) -> dict[int, bytes]:
        """Frame index -> encoded image, for the episode at `position`."""
        with self._lock:
            while self._submitted < len(self.episodes) and self._submitted <= position + self.ahead:
                self._pending[self._submitted] = self._pool.submit(self.encoded, self.episodes[self._submitted])
                self._submitted += 1
            future = self._pending.pop(position)
        return future.result()

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def encoded(self, episode: Episode) -> dict[int, bytes]:
        import cv2
        from lerobot.datasets.video_utils import decode_video_frames

        wanted = sorted({i for s in episode.segments for i in s.frame_indices})
        meta = self.dataset.meta
        video = self.dataset.root / meta.get_video_file_path(episode.index, self.camera)
        offset = float(meta.episodes[episode.index][f"videos/{self.camera}/from_timestamp"])
        times = [offset + float(episode.timestamps[i]) for i in wanted]
        try:
            decoded = decode_video_frames(video, times, self.dataset.tolerance_s, lerobot_io.VIDEO_BACKEND, return_uint8=True)
        except Exception as err:  # noqa: BLE001 - name the file and the episode
            raise LabelerError(f"{video}: cannot decode episode {episode.index}'s frames of {self.camera}: {type(err).__name__}: {err}") from err
        images = {}
        for i, frame in zip(wanted, decoded, strict=True):
            rgb = frame.permute(1, 2, 0).numpy()
            ok, data = cv2.imencode(self._extension, np.ascontiguousarray(rgb[:, :, ::-1]))
            if not ok:
                raise LabelerError(f"{video}: episode {episode.index} frame {i}: could not encode as {self._extension}")
            images[i] = data.tobytes()
        return images


class _EpisodeLabeler:
    """Labels the segments of one episode in order (each prompt holds the labels before it)."""

    def __init__(self, labeler: Labeler, episodes: list[Episode], cache: LabelCache | None, frames: _FrameSource | None, reply_attempts: int, on_segment: Callable[[], None]):
        self.labeler = labeler
        self.episodes = episodes
        self.cache = cache
        self.frames = frames
        self.reply_attempts = reply_attempts
        self.on_segment = on_segment
        self.reply_validator = jsonschema.Draft202012Validator(load_schema(REPLY_SCHEMA))
        self._lock = threading.Lock()
        self.labeler_calls = 0

    def label_episode(self, position: int) -> list[dict[str, Any]]:
        episode = self.episodes[position]
        records: list[dict[str, Any]] = []
        images: dict[int, bytes] = {}
        broken = None
        if self.frames is not None:
            try:
                images = self.frames.take(position)
            except LabelerError as err:
                broken = str(err)
        previous: list[str] = []
        for segment in episode.segments:
            record = _record(episode, segment, self.labeler)
            if broken is not None:
                record.update(error=broken)
            elif len(previous) < segment.segment_index:
                record.update(error=f"not asked: segment {len(previous)} of episode {episode.index} failed, and its label is part of this prompt")
            else:
                request = SegmentRequest(
                    episode_index=episode.index,
                    segment_index=segment.segment_index,
                    segment_count=segment.segment_count,
                    task=episode.task,
                    start_frame=segment.start_frame,
                    end_frame=segment.end_frame,
                    start_time=segment.start_time,
                    end_time=segment.end_time,
                    frame_indices=segment.frame_indices,
                    frame_times=segment.frame_times,
                    previous_labels=tuple(previous),
                    images=tuple(images[i] for i in segment.frame_indices) if images else (),
                    image_mime=self.frames.mime if self.frames is not None else "image/png",
                    signals=episode.signals,
                )
                record.update(self._label(request))
                if record["status"] == LABELED:
                    previous.append(record["text"])
            records.append(record)
            self.on_segment()
        return records

    def _label(self, request: SegmentRequest) -> dict[str, Any]:
        key = cache_key(self.labeler, request) if self.cache is not None else None
        if key is not None:
            cached = self.cache.get(key)
            if cached is not None and self._problem(cached.reply) is None:
                return {"status": LABELED, "text": _text(cached.reply), "model": cached.model, "cache_hit": True, "latency_s": None, "attempts": 0}
        started = time.perf_counter()
        error = "no attempt made"
        for attempt in range(1, self.reply_attempts + 1):
            with self._lock:
                self.labeler_calls += 1
            try:
                reply = self.labeler.label(request)
            except InvalidReply as err:
                error = f"invalid reply: {err}"
                continue
            except LabelerError as err:
                return {"status": FAILED, "error": str(err), "attempts": attempt}
            except Exception as err:  # noqa: BLE001 - a plugin's bug fails its segment, not the run
                return {"status": FAILED, "error": f"the labeler raised {type(err).__name__}: {err}", "attempts": attempt}
            problem = self._problem(reply)
            if problem is not None:
                error = f"the reply breaks schemas/labeler_reply.schema.json: {problem}"
                continue
            latency = time.perf_counter() - started
            if key is not None:
                self.cache.put(key, CachedReply(reply=reply, model=self.labeler.model, latency_s=latency))
            return {"status": LABELED, "text": _text(reply), "cache_hit": False, "latency_s": round(latency, 6), "attempts": attempt}
        return {"status": FAILED, "error": f"{error} (after {self.reply_attempts} attempts)", "attempts": self.reply_attempts}

    def _problem(self, reply: Any) -> str | None:
        error = jsonschema.exceptions.best_match(self.reply_validator.iter_errors(reply))
        if error is None:
            return None
        where = "/".join(map(str, error.absolute_path)) or "the reply"
        return f"{where}: {error.message}"


def _text(reply: dict[str, Any]) -> str:
    return " ".join(reply["subtask"].split())


def _record(episode: Episode, segment: Segment, labeler: Labeler) -> dict[str, Any]:
    return {
        "episode_index": episode.index,
        "segment_index": segment.segment_index,
        "start_frame": segment.start_frame,
        "end_frame": segment.end_frame,
        "start_time": segment.start_time,
        "end_time": segment.end_time,
        "frames": list(segment.frame_indices),
        "task": episode.task,
        "labeler": labeler.name,
        "model": labeler.model,
        "status": FAILED,
        "text": None,
        "cache_hit": False,
        "latency_s": None,
        "attempts": 0,
    }


def build_report(config: AnnotateConfig, root: Path, out: Path, labeler: Labeler, camera: str | None, episodes: list[Episode], annotations: list[dict[str, Any]], worker: _EpisodeLabeler, labeling_seconds: float) -> dict[str, Any]:
    latencies = [a["latency_s"] for a in annotations if a["latency_s"] is not None]
    labeled = sum(a["status"] == LABELED for a in annotations)
    return {
        "stage": "annotate",
        "dataset": str(root),
        "out": str(out),
        "settings": {
            "labeler": labeler.name,
            "labeler_settings": labeler.settings(),
            "model": labeler.model,
            "segment_seconds": config.segment_seconds,
            "frames_per_segment": config.frames_per_segment,
            "camera": camera,
            "image_format": config.image_format if camera else None,
            "concurrency": config.concurrency,
            "reply_attempts": config.reply_attempts,
            "cache_dir": str(config.cache_dir or default_cache_dir(root)) if labeler.cacheable else None,
        },
        "totals": {
            "episodes": len(episodes),
            "segments": len(annotations),
            "labeled": labeled,
            "failed": len(annotations) - labeled,
            "cache_hits": sum(a["cache_hit"] for a in annotations),
            "labeler_calls": worker.labeler_calls,
            "model_calls": labeler.requests_sent,
        },
        "latency_s": {
            "calls": len(latencies),
            "mean": round(float(np.mean(latencies)), 6) if latencies else None,
            "p95": round(float(np.percentile(latencies, 95)), 6) if latencies else None,
        },
        "failures": [
            {k: a[k] for k in ("episode_index", "segment_index", "start_frame", "end_frame", "error")} for a in annotations if a["status"] == FAILED
        ],
        "labeling_seconds": round(labeling_seconds, 3),
    }
