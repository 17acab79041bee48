"""`ingest`: real-robot recordings (ROS1 bags, rosbag2 folders, bare MCAP) -> one LeRobot dataset.

Per recording, one pass reads every configured topic, keeping each stream's timestamps (header
stamps or log times) and its joint / gripper / action values, and decodes and resizes, in
threads while the read goes on, only the camera messages some frame time will take. The
streams are then resampled as-of onto a fixed fps clock (`dvla_data.sync`): frames with a stale
stream are dropped and counted. Each recording becomes a one-episode dataset (more if split) in
the staging folder with a result record beside it, so a killed run resumes file by file; at
the end the episodes are merged in input order and published whole, whatever the number of
workers."""

from __future__ import annotations

import os
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import yaml

from dvla_data import lerobot_io
from dvla_data.executors import LocalExecutor, SerialExecutor, ShardFailure
from dvla_data.reports import validate_report
from dvla_data.sources.bags import BagInputError, Recording, find_recordings, open_recording
from dvla_data.sources.ros_messages import (
    CAMERA_TYPES,
    JOINT_STATE,
    JointPicker,
    MessageFieldError,
    get_field,
    header_stamp_ns,
    image_rgb,
    numeric_vector,
    resize_rgb,
)
from dvla_data.stages.ingest_images import StreamedImages
from dvla_data.stages.sharded import ShardedOutcome, ShardedRun
from dvla_data.sync import NS, Selection, Stream, as_of, default_max_age_ns, estimate_rate, frame_clock

HEADER, LOG = "header", "log"
STATE, GRIPPER, ACTION, SPLIT = "state", "gripper", "action", "split"
STATE_FEATURE, ACTION_FEATURE = "observation.state", "action"
GRIPPER_WIDTH = "gripper_width"
SOURCE_TIME = "source_time_ns"  # per frame: the frame's time on the recording's clock
NO_NEXT_STATE = "no_next_state"
OK, ERROR = "ok", "error"
PROGRESS_EVERY = 200  # messages between progress updates from a worker


class IngestConfigError(ValueError):
    """A config that does not fit `schemas/ingest_config.schema.json` (or cannot be read)."""


@dataclass(frozen=True)
class TopicConfig:
    """Where a feature comes from. `time`/`rate`/`max_age` override the config-wide clock
    choice, the rate estimated from the data, and its default staleness limit (1.5 / rate)."""

    topic: str
    time: str | None = None
    rate: float | None = None  # Hz
    max_age: float | None = None  # seconds
    joints: tuple[str, ...] = ()  # JointState topics: which joints, by name
    field: str | None = None  # action topics: the message field (dotted path)
    names: tuple[str, ...] = ()  # action topics: a name per dimension
    scale: float | None = None  # gripper: width = scale * sum of finger positions

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any]) -> "TopicConfig":
        values = dict(mapping)
        for key in ("joints", "names"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)

    def to_mapping(self) -> dict[str, Any]:
        out: dict[str, Any] = {"topic": self.topic}
        for key in ("time", "rate", "max_age", "field", "scale"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        for key in ("joints", "names"):
            if getattr(self, key):
                out[key] = list(getattr(self, key))
        return out


@dataclass(frozen=True)
class SplitConfig:
    """Split a recording into episodes at gaps longer than `gap` seconds between kept frames,
    or at each message of `topic` (an episode-start marker)."""

    gap: float | None = None
    topic: str | None = None
    time: str | None = None

    def to_mapping(self) -> dict[str, Any]:
        return {k: v for k, v in (("gap", self.gap), ("topic", self.topic), ("time", self.time)) if v is not None}


@dataclass
class IngestConfig:
    fps: int
    cameras: dict[str, TopicConfig]
    state: TopicConfig
    gripper: TopicConfig | None = None
    action: TopicConfig | None = None  # None: derived from the next frame's state
    resolution: tuple[int, int] = (256, 256)  # height, width
    resize: str = "stretch"
    time: str = HEADER
    task: str | None = None
    robot_type: str = "franka"
    split: SplitConfig | None = None
    paths: list[Path] = field(default_factory=list)
    out: Path | None = None
    workers: int = 1
    overwrite: bool = False
    resume: bool = False

    @classmethod
    def from_mapping(
        cls,
        mapping: Mapping[str, Any],
        *,
        paths: list[Path] | None = None,
        out: Path | None = None,
        workers: int | None = None,
        overwrite: bool = False,
        resume: bool = False,
    ) -> "IngestConfig":
        """The config from its YAML mapping (validated against the schema); `paths`, `out` and
        `workers` given here win over the mapping's own."""
        try:
            validate_report(dict(mapping), "ingest_config")
        except jsonschema.ValidationError as err:
            where = ".".join(str(p) for p in err.absolute_path) or "(top level)"
            raise IngestConfigError(f"config {where}: {err.message}") from None
        m = dict(mapping)
        resolution = m.get("resolution", [256, 256])
        resolution = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
        optional = lambda key: TopicConfig.from_mapping(m[key]) if m.get(key) else None  # noqa: E731
        return cls(
            fps=m["fps"],
            cameras={feature: TopicConfig.from_mapping(c) for feature, c in m["cameras"].items()},
            state=TopicConfig.from_mapping(m["state"]),
            gripper=optional("gripper"),
            action=optional("action"),
            resolution=resolution,
            resize=m.get("resize", "stretch"),
            time=m.get("time", HEADER),
            task=m.get("task"),
            robot_type=m.get("robot_type", "franka"),
            split=SplitConfig(**m["split"]) if m.get("split") else None,
            paths=[Path(p) for p in (paths if paths is not None else m.get("paths", []))],
            out=Path(out) if out is not None else (Path(m["out"]) if m.get("out") else None),
            workers=workers if workers is not None else m.get("workers", 1),
            overwrite=overwrite,
            resume=resume,
        )

    @classmethod
    def from_yaml(cls, path: Path, **overrides: Any) -> "IngestConfig":
        path = Path(path)
        try:
            mapping = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as err:
            raise IngestConfigError(f"{path}: cannot read the config: {err}") from None
        if not isinstance(mapping, dict):
            raise IngestConfigError(f"{path}: the config must be a mapping of keys (fps, cameras, state, ...)")
        try:
            return cls.from_mapping(mapping, **overrides)
        except IngestConfigError as err:
            raise IngestConfigError(f"{path}: {err}") from None

    def to_mapping(self) -> dict[str, Any]:
        """The settings in the YAML's shape (what a resumed run must match; what the report shows)."""
        return {
            "fps": self.fps,
            "resolution": list(self.resolution),
            "resize": self.resize,
            "time": self.time,
            "task": self.task,
            "robot_type": self.robot_type,
            "cameras": {k: c.to_mapping() for k, c in self.cameras.items()},
            "state": self.state.to_mapping(),
            "gripper": self.gripper.to_mapping() if self.gripper else None,
            "action": self.action.to_mapping() if self.action else None,
            "split": self.split.to_mapping() if self.split else None,
        }

    def fingerprint(self) -> dict[str, Any]:
        return {"config": self.to_mapping(), "paths": [str(Path(p).absolute()) for p in self.paths]}

    @property
    def state_names(self) -> list[str]:
        return list(self.state.joints) + ([GRIPPER_WIDTH] if self.gripper else [])

    def gripper_scale(self) -> float:
        # Franka fingers move symmetrically, each by half the width: one finger listed -> x2.
        if self.gripper is None:
            return 0.0
        return self.gripper.scale if self.gripper.scale is not None else 2.0 / len(self.gripper.joints)


# -- reading and synchronising one recording --------------------------------------------------
@dataclass
class _Role:
    """One configured stream of a recording: what it is, how to time and read its messages."""

    name: str
    config: TopicConfig
    msgtype: str
    time: str
    extract: Callable[[Any], np.ndarray] | None = None  # vector streams; cameras and markers: None
    stamps: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    @property
    def topic(self) -> str:
        return self.config.topic

    def add(self, msg: Any, log_ns: int) -> None:
        self.stamps.append(header_stamp_ns(msg) if self.time == HEADER else log_ns)
        if self.extract is not None:
            self.values.append(self.extract(msg))


@dataclass
class EpisodeFrames:
    frames: dict[str, Any]  # arrays; cameras' are `EpisodeImages` (read once, in order)
    task: str
    start_ns: int
    end_ns: int


@dataclass
class RecordingResult:
    episodes: list[EpisodeFrames]
    action_names: list[str]
    stats: dict[str, Any]


class RecordingIngest:
    """Reads and synchronises one recording into episodes (no writing); their camera images
    are decoded while the writer reads them."""

    def __init__(self, config: IngestConfig, recording: Recording, progress: Callable[..., None] | None = None):
        self.config = config
        self.recording = recording
        self.path = recording.path
        self.progress = progress or (lambda *message: None)
        self._action_names: list[str] | None = None  # from the first action message
        self._images: StreamedImages | None = None

    def error(self, message: str, topic: str | None = None, field: str | None = None) -> BagInputError:
        return BagInputError(self.path, message, topic=topic, field=field)

    # roles ---------------------------------------------------------------------------------
    def _msgtype(self, topic: str, where: str) -> str:
        info = self.recording.topics.get(topic)
        if info is None:
            have = ", ".join(sorted(self.recording.topics)) or "none"
            raise self.error(f"required topic is missing (config {where}; the recording has: {have})", topic=topic, field=where)
        if info.count == 0:
            raise self.error(f"required topic has no messages (config {where})", topic=topic, field=where)
        return info.msgtype

    def _role(self, name: str, cfg: TopicConfig, where: str) -> _Role:
        return _Role(name=name, config=cfg, msgtype=self._msgtype(cfg.topic, f"{where}.topic"), time=cfg.time or self.config.time)

    def roles(self) -> list[_Role]:
        config = self.config
        roles = []
        for feature, cfg in config.cameras.items():
            role = self._role(feature, cfg, f"cameras.{feature}")
            if role.msgtype not in CAMERA_TYPES:
                raise self.error(f"message type {role.msgtype} is not a camera image (expected {' or '.join(CAMERA_TYPES)})", role.topic, "msgtype")
            roles.append(role)
        state = self._role(STATE, config.state, STATE)
        self._require_joint_state(state)
        state.extract = JointPicker(config.state.joints, config.state.field or "position")
        roles.append(state)
        if config.gripper is not None:
            gripper = self._role(GRIPPER, config.gripper, GRIPPER)
            self._require_joint_state(gripper)
            fingers, scale = JointPicker(config.gripper.joints, config.gripper.field or "position"), config.gripper_scale()
            gripper.extract = lambda msg: np.asarray([scale * fingers(msg).sum()])
            roles.append(gripper)
        if config.action is not None:
            action = self._role(ACTION, config.action, ACTION)
            action.extract = self._action_extractor(action)
            roles.append(action)
        if config.split is not None and config.split.topic:
            marker = TopicConfig(topic=config.split.topic, time=config.split.time)
            roles.append(_Role(SPLIT, marker, self._msgtype(marker.topic, "split.topic"), marker.time or config.time))
        return roles

    def _require_joint_state(self, role: _Role) -> None:
        if role.msgtype != JOINT_STATE:
            raise self.error(f"message type {role.msgtype} is not {JOINT_STATE}", role.topic, "msgtype")

    def _action_extractor(self, role: _Role) -> Callable[[Any], np.ndarray]:
        cfg = role.config
        if role.msgtype == JOINT_STATE:
            return JointPicker(cfg.joints or self.config.state.joints, cfg.field or "position")
        path = cfg.field

        def extract(msg: Any) -> np.ndarray:
            fieldpath = path if path is not None else ("data" if hasattr(msg, "data") else "")
            vector, names = numeric_vector(get_field(msg, fieldpath) if fieldpath else msg, fieldpath)
            if self._action_names is None:
                self._action_names = names
            elif len(names) != len(self._action_names):
                raise MessageFieldError(fieldpath or "(message)", f"has {len(names)} values, earlier messages {len(self._action_names)}")
            return vector

        return extract

    def action_names(self, dims: int) -> list[str]:
        cfg = self.config.action
        if cfg is None:
            return [f"next.{name}" for name in self.config.state_names]
        if cfg.names:
            if len(cfg.names) != dims:
                raise self.error(f"config action.names has {len(cfg.names)} names for {dims} values", cfg.topic, "action.names")
            return list(cfg.names)
        if self.recording.topics[cfg.topic].msgtype == JOINT_STATE:
            return list(cfg.joints or self.config.state.joints)
        return list(self._action_names or [])

    # passes --------------------------------------------------------------------------------
    def run(self) -> RecordingResult:
        """Episodes whose camera features stream their images from a second pass over the
        recording as they are read (once, in order), until `close`."""
        roles = self.roles()
        task = self.task()  # before the work: a missing task is known from the start
        counts = self._read_streams(roles)
        return self._synchronise(roles, counts, task)

    def close(self) -> None:
        if self._images is not None:
            self._images.close()
            self._images = None

    def __enter__(self) -> "RecordingIngest":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _synchronise(self, roles: list[_Role], counts: Counter, task: str) -> RecordingResult:
        config = self.config
        by_name = {r.name: r for r in roles}
        synced = [r for r in roles if r.name != SPLIT]
        streams = {r.name: self._stream(r) for r in synced}
        clock = frame_clock(list(streams.values()), config.fps)
        if clock.size == 0:
            spans = "; ".join(f"{r.name} ({r.topic}) {min(r.stamps) / NS:.3f}-{max(r.stamps) / NS:.3f} s" for r in synced)
            raise self.error(f"the streams never overlap in time ({spans}): check the `time` setting (header stamps vs log times)")
        selections = {name: as_of(stream, clock) for name, stream in streams.items()}

        keep = np.logical_and.reduce([s.fresh for s in selections.values()])
        episode_of = self._marker_episodes(by_name.get(SPLIT), clock)
        reasons = {f"stale {name}": int((~s.fresh).sum()) for name, s in selections.items()}
        if config.action is None:  # the action is the state at the next frame time
            state_streams = [selections[STATE]] + ([selections[GRIPPER]] if config.gripper else [])
            next_fresh = np.logical_and.reduce([s.fresh for s in state_streams])[1:] & (episode_of[1:] == episode_of[:-1])
            has_next = np.append(next_fresh, False)
            reasons[NO_NEXT_STATE] = int((~has_next).sum())
            keep &= has_next
        kept = np.flatnonzero(keep)
        if kept.size == 0:
            raise self.error(f"no frame has every stream fresh ({', '.join(f'{k}: {v}' for k, v in reasons.items() if v)} of {clock.size} frames)")

        vectors = {name: np.stack(by_name[name].values) for name in (STATE, GRIPPER, ACTION) if name in by_name}
        frames = {STATE_FEATURE: self._state_at(vectors, selections, kept)}
        if config.action is None:
            frames[ACTION_FEATURE] = self._state_at(vectors, selections, kept + 1)
        else:
            frames[ACTION_FEATURE] = vectors[ACTION][selections[ACTION].index[kept]].astype(np.float32)
        action_names = self.action_names(frames[ACTION_FEATURE].shape[1])
        frames[SOURCE_TIME] = clock[kept].reshape(-1, 1)
        cameras = {name: (by_name[name].topic, self._decoder(by_name[name])) for name in self.config.cameras}
        self.close()  # a second run's images replace the first's
        self._images = StreamedImages(
            self.recording, cameras, {name: selections[name].index[kept] for name in cameras}, self.error, decode_threads()
        )

        segments = self._segments(clock, kept, episode_of)
        episodes = [
            EpisodeFrames(
                {**{k: v[a:b] for k, v in frames.items()}, **{name: self._images.episode(name, a, b) for name in cameras}},
                task, int(clock[kept[a]]), int(clock[kept[b - 1]]),
            )
            for a, b in segments
        ]
        stats = {
            "messages": dict(counts),
            "clock_frames": int(clock.size),
            "frames": int(kept.size),
            "episodes": len(episodes),
            "task": task,
            "start_ns": int(clock[0]),
            "dropped": {"total": int(clock.size - kept.size), "reasons": reasons},
            "streams": [self._stream_stats(by_name[name], streams[name], selections[name], kept) for name in streams],
        }
        return RecordingResult(episodes=episodes, action_names=action_names, stats=stats)

    def _read_streams(self, roles: list[_Role]) -> Counter:
        """The first pass over the recording: every stream's stamps and values (camera images
        are decoded in the second pass, once the frames that take them are known)."""
        by_topic: dict[str, list[_Role]] = {}
        for role in roles:
            by_topic.setdefault(role.topic, []).append(role)
        counts: Counter = Counter({topic: 0 for topic in by_topic})
        self.progress("start", "read", sum(self.recording.topics[t].count for t in by_topic))
        read = 0
        for topic, log_ns, msg in self.recording.messages(by_topic):
            k = counts[topic]
            counts[topic] += 1
            read += 1
            for role in by_topic[topic]:
                try:
                    role.add(msg, log_ns)
                except MessageFieldError as err:
                    raise self.error(f"message {k}: {err.message}", topic, err.field) from None
            if read % PROGRESS_EVERY == 0:
                self.progress("advance", PROGRESS_EVERY)
        for role in roles:
            if not role.stamps:
                raise self.error("required topic has no messages", role.topic)
            if role.time == HEADER and min(role.stamps) <= 0:
                raise self.error("header stamps are 0 (the publisher does not set them): use time: log for this topic", role.topic, "header.stamp")
        return counts

    def _stream(self, role: _Role) -> Stream:
        stamps = np.asarray(role.stamps, np.int64)
        if role.config.max_age is not None:
            return Stream(role.name, stamps, int(round(role.config.max_age * NS)))
        rate = role.config.rate or estimate_rate(stamps)
        if rate is None:
            raise self.error("cannot estimate the message rate from a single timestamp: set `rate` or `max_age` for it", role.topic, "rate")
        return Stream(role.name, stamps, default_max_age_ns(rate))

    def _state_at(self, vectors: dict[str, np.ndarray], selections: dict[str, Selection], frames: np.ndarray) -> np.ndarray:
        parts = [vectors[STATE][selections[STATE].index[frames]]]
        if self.config.gripper is not None:
            parts.append(vectors[GRIPPER][selections[GRIPPER].index[frames]])
        return np.concatenate(parts, axis=1).astype(np.float32)

    def _marker_episodes(self, marker: _Role | None, clock: np.ndarray) -> np.ndarray:
        """Per clock frame, the number of episode-start markers at or before it."""
        if marker is None:
            return np.zeros(clock.size, np.int64)
        return np.searchsorted(np.sort(np.asarray(marker.stamps, np.int64)), clock, side="right")

    def _segments(self, clock: np.ndarray, kept: np.ndarray, episode_of: np.ndarray) -> list[tuple[int, int]]:
        """Episodes as [start, stop) ranges of the kept frames."""
        breaks = episode_of[kept][1:] != episode_of[kept][:-1]
        split = self.config.split
        if split is not None and split.gap is not None:
            breaks |= np.diff(clock[kept]) > int(round(split.gap * NS))
        bounds = [0, *(np.flatnonzero(breaks) + 1).tolist(), kept.size]
        return list(zip(bounds[:-1], bounds[1:]))

    def _decoder(self, role: _Role) -> Callable[[Any], np.ndarray]:
        height, width = self.config.resolution

        def decode(msg: Any) -> np.ndarray:
            try:
                return resize_rgb(image_rgb(msg, role.msgtype), height, width, self.config.resize)
            except MessageFieldError:
                raise
            except Exception as err:  # noqa: BLE001 - OpenCV on a malformed image
                raise MessageFieldError("data", f"cannot decode the image: {type(err).__name__}: {err}") from err

        return decode

    def _stream_stats(self, role: _Role, stream: Stream, selection: Selection, kept: np.ndarray) -> dict[str, Any]:
        ages_ms = selection.age_ns[kept] / 1e6
        rate = role.config.rate or estimate_rate(stream.stamps)
        return {
            "name": role.name,
            "topic": role.topic,
            "msgtype": role.msgtype,
            "time": role.time,
            "messages": len(role.stamps),
            "rate_hz": round(rate, 3) if rate else None,
            "rate_from": "config" if role.config.rate else "data",
            "max_age_ms": round(stream.max_age_ns / 1e6, 3),
            "skew_ms": {"max": round(float(ages_ms.max()), 3), "mean": round(float(ages_ms.mean()), 3)},
            "stale_frames": int((~selection.fresh).sum()),
        }

    def task(self) -> str:
        """The sidecar `<name>.task.txt` beside the recording, else the bag's `task` metadata,
        else the config's `task`."""
        sidecar = self.path.parent / f"{self.path.stem if self.path.is_file() else self.path.name}.task.txt"
        if sidecar.is_file() and sidecar.read_text().strip():
            return sidecar.read_text().strip()
        if self.recording.metadata.get("task"):
            return self.recording.metadata["task"]
        if self.config.task:
            return self.config.task
        raise self.error(f"no task: set `task` in the config, write it in {sidecar.name} beside the recording, or record a `task` metadata entry", field="task")


def decode_threads() -> int:
    """Image decoding threads: the cores this process may use (a worker's share under --workers)."""
    return max(1, int(os.environ.get("OMP_NUM_THREADS") or os.cpu_count() or 1))


# -- worker side ------------------------------------------------------------------------------
def dataset_spec(config: IngestConfig, action_names: list[str]) -> lerobot_io.DatasetSpec:
    height, width = config.resolution
    features = {feature: lerobot_io.video_feature(height, width) for feature in config.cameras}
    features[STATE_FEATURE] = lerobot_io.vector_feature(config.state_names)
    features[ACTION_FEATURE] = lerobot_io.vector_feature(action_names)
    features[SOURCE_TIME] = lerobot_io.scalar_feature("int64")
    return lerobot_io.DatasetSpec(fps=config.fps, features=features, robot_type=config.robot_type)


@dataclass(frozen=True)
class RecordingJob:
    index: int
    path: Path
    config: IngestConfig
    staging: Path
    progress: Any = None  # a multiprocessing queue, or None

    @property
    def episode_dir(self) -> Path:
        return self.staging / "episodes" / f"{self.index:06d}"

    @property
    def result_path(self) -> Path:
        return self.staging / "results" / f"{self.index:06d}.json"


def process_recording(job: RecordingJob) -> dict[str, Any]:
    """Ingest one recording into its own dataset; returns its result record."""
    record: dict[str, Any] = {"index": job.index, "path": str(job.path)}
    progress = (lambda *message: job.progress.put((job.index, *message))) if job.progress is not None else None
    started = time.perf_counter()
    try:
        with open_recording(job.path) as recording, RecordingIngest(job.config, recording, progress) as ingest:
            record["kind"] = recording.kind
            result = ingest.run()
            record.update(result.stats, action_names=result.action_names)
            if progress:
                progress("start", "write", 0)
            with lerobot_io.fresh_dir(job.episode_dir) as root:
                episodes = ((e.frames, e.task) for e in result.episodes)
                lerobot_io.write_dataset(root, dataset_spec(job.config, result.action_names), episodes)
        record.update(status=OK, episode_spans=[[e.start_ns, e.end_ns, len(e.frames[SOURCE_TIME])] for e in result.episodes])
    except BagInputError as err:
        record.update(status=ERROR, error=err.as_dict())
    except Exception as err:  # noqa: BLE001 - one bad recording must not stop the others
        record.update(status=ERROR, error={"path": str(job.path), "topic": None, "field": None, "error": f"{type(err).__name__}: {err}"})
    record["seconds"] = round(time.perf_counter() - started, 3)
    lerobot_io.write_json_atomic(job.result_path, record)
    if progress:
        progress("done")
    return record


# -- driver side ------------------------------------------------------------------------------
class IngestStage:
    """Recordings -> one LeRobot dataset, plus `meta/dvla/ingest_report.json`."""

    name = "ingest"

    def __init__(self, config: IngestConfig):
        self.config = config

    def run(self, executor: LocalExecutor | None = None, progress: Any = None) -> ShardedOutcome:
        """Raises BagInputError (a path that is not there / holds no recordings), IngestConfigError,
        OutputExistsError before any work; per-recording problems end up in the report."""
        config = self.config
        if config.out is None:
            raise IngestConfigError("no output folder: pass --out")
        if not config.paths:
            raise IngestConfigError("no input recordings given")
        if executor is None:  # one worker: no process to start, no second lerobot import
            executor = LocalExecutor(config.workers) if config.workers > 1 else SerialExecutor()
        started = time.perf_counter()
        paths = find_recordings(config.paths)
        run = ShardedRun(self.name, config.out, overwrite=config.overwrite, resume=config.resume)
        report = run.published_report()
        if report is not None:
            return ShardedOutcome(out=run.output.out, report=report, errors=report["errors"])
        run.check_settings(config.fingerprint())

        jobs = [RecordingJob(index=i, path=p, config=config, staging=run.staging) for i, p in enumerate(paths)]
        ordered = run.run_shards(
            executor, process_recording, jobs, finished=_finished, failed=_failed,
            names={job.index: job.path.name for job in jobs}, overall="recordings", progress=progress,
        )
        _reject_mismatched_actions(ordered)
        errors = [r["error"] for r in ordered if r["status"] == ERROR]
        report = build_report(config, ordered, errors, time.perf_counter() - started)
        kept = [r for r in ordered if r["status"] == OK]
        if not kept:  # nothing to resume from: leave no trace
            run.discard()
            return ShardedOutcome(out=None, report=report, errors=errors or [{"path": None, "topic": None, "field": None, "error": "no recording was ingested"}])
        out = run.publish([jobs[r["index"]].episode_dir for r in kept], lambda root: self._write_metadata(root, kept, report))
        return ShardedOutcome(out=out, report=report, errors=errors)

    def _write_metadata(self, root: Path, kept: list[dict[str, Any]], report: dict[str, Any]) -> None:
        config = self.config
        lerobot_io.write_meta_json(root, "ingest_report", report)
        episodes = []
        for r in kept:
            for j, (start_ns, end_ns, frames) in enumerate(r["episode_spans"]):
                # demo_key: the episode within its recording (as regenerate's demo keys within a file)
                episodes.append({"episode_index": len(episodes), "source_file": r["path"], "demo_key": f"episode_{j}", "kind": r["kind"],
                                 "task": r["task"], "start_ns": start_ns, "end_ns": end_ns, "frames": frames})
        lerobot_io.write_meta_json(root, "episodes", episodes)
        if config.action is None:
            action = {"source": "derived", "description": "observation.state at the next frame time (t + 1/fps): absolute joint positions"
                      + (" and gripper width" if config.gripper else "") + "; frames without a fresh next state are dropped"}
        else:
            action = {"source": "topic", "topic": config.action.topic, "field": config.action.field,
                      "description": f"latest message of {config.action.topic} at or before the frame time"}
        action["names"] = kept[0]["action_names"]
        lerobot_io.write_meta_json(
            root,
            "dataset",
            {
                "made_by": "dvla-data ingest",
                "cameras": {feature: c.topic for feature, c in config.cameras.items()},
                "image_convention": f"RGB, resized to {config.resolution[0]}x{config.resolution[1]} (height x width) with OpenCV ({config.resize})",
                "state": {
                    "names": config.state_names,
                    "joints_topic": config.state.topic,
                    "gripper_topic": config.gripper.topic if config.gripper else None,
                    "gripper_width": f"{config.gripper_scale()} x sum of {', '.join(config.gripper.joints)} positions" if config.gripper else None,
                },
                "action": action,
                "time": f"{config.time} stamps; frames every 1/{config.fps} s from the first time every stream has a message; "
                        "each feature is its stream's latest message at or before the frame time, no older than max_age",
                SOURCE_TIME: "the frame's time on the recording's clock (ns); dropped frames leave gaps in it",
                "settings": config.to_mapping(),
            },
        )


def _finished(job: RecordingJob, record: dict[str, Any]) -> bool:
    """A recording an earlier, interrupted run ingested; half-done and failed ones are redone
    (a failed file may have been fixed since)."""
    return record["path"] == str(job.path) and record["status"] == OK and lerobot_io.is_dataset(job.episode_dir)


def _failed(job: RecordingJob, failure: ShardFailure) -> dict[str, Any]:
    error = {"path": str(job.path), "topic": None, "field": None, "error": failure.error}
    return {"index": job.index, "path": str(job.path), "status": ERROR, "error": error, "seconds": 0.0}


def _reject_mismatched_actions(records: list[dict[str, Any]]) -> None:
    """Every episode of a dataset must have the same action dimensions (a merge needs equal features)."""
    reference = next((r["action_names"] for r in records if r["status"] == OK), None)
    for r in records:
        if r["status"] == OK and r["action_names"] != reference:
            r.update(status=ERROR, error={"path": r["path"], "topic": None, "field": "action",
                                          "error": f"action has dimensions {r['action_names']}, earlier recordings {reference}"})


def build_report(config: IngestConfig, records: list[dict[str, Any]], errors: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    ok = [r for r in records if r["status"] == OK]
    report = {
        "stage": "ingest",
        "settings": {**config.to_mapping(), "workers": config.workers},
        "totals": {
            "files": len(records),
            "ok": len(ok),
            "errors": len(records) - len(ok),
            "episodes": sum(r["episodes"] for r in ok),
            "frames": sum(r["frames"] for r in ok),
            "dropped": sum(r["dropped"]["total"] for r in ok),
        },
        "files": [{k: v for k, v in r.items() if k not in ("episode_spans", "action_names")} for r in records],
        "errors": errors,
        "seconds": round(seconds, 3),
    }
    validate_report(report, "ingest_report")
    return report

