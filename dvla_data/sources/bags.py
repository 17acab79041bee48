"""Robot recordings without a ROS installation: ROS1 `.bag` files and rosbag2 folders (sqlite3 or
mcap storage) through rosbags' `AnyReader`, bare `.mcap` files (ROS1 or ROS2 profile) through
`mcap` with the mcap-ros1-support / mcap-ros2-support decoders.

A `Recording` lists its topics (message types normalised to `pkg/msg/Type`) and streams decoded
messages of the topics asked for, in log-time order; each topic's messages come in the same
order on every pass, so a caller can read timestamps first and images later by position.
"""

from __future__ import annotations

import contextlib
from collections.abc import Collection, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from dvla_data.sources.ros_messages import normalize_msgtype

ROS1_BAG = "ros1-bag"
ROSBAG2_SQLITE3 = "rosbag2-sqlite3"
ROSBAG2_MCAP = "rosbag2-mcap"
MCAP_ROS1 = "mcap-ros1"
MCAP_ROS2 = "mcap-ros2"


class BagInputError(Exception):
    """Bad input, naming the file, and the topic and field where it is about one."""

    def __init__(self, path: Path | str, message: str, topic: str | None = None, field: str | None = None):
        self.path = str(path)
        self.message = message
        self.topic = topic
        self.field = field
        where = self.path + (f" topic {topic}" if topic else "") + (f" field {field}" if field else "")
        super().__init__(f"{where}: {message}")

    def as_dict(self) -> dict[str, Any]:
        return {"path": self.path, "topic": self.topic, "field": self.field, "error": self.message}


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str
    count: int


def is_rosbag2_folder(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def find_recordings(paths: Iterable[Path]) -> list[Path]:
    """Recordings named by `paths`: `.bag` and `.mcap` files, rosbag2 folders, and folders of
    any of these (searched recursively, sorted; files inside rosbag2 folders are theirs)."""
    found: list[Path] = []
    for path in map(Path, paths):
        if not path.exists():
            raise BagInputError(path, "no such file or folder")
        if path.is_file():
            if path.suffix == ".db3":
                raise BagInputError(path, "a rosbag2 sqlite3 storage file: pass its rosbag2 folder (the one with metadata.yaml)")
            if path.suffix not in (".bag", ".mcap"):
                raise BagInputError(path, "not a recording: expected a .bag or .mcap file, a rosbag2 folder or a folder of them")
            found.append(path)
        elif is_rosbag2_folder(path):
            found.append(path)
        else:
            inside = sorted(_walk(path))
            if not inside:
                raise BagInputError(path, "no recordings (.bag, .mcap, rosbag2 folders) in this folder")
            found.extend(inside)
    return list(dict.fromkeys(p.absolute() for p in found))


def _walk(folder: Path) -> Iterator[Path]:
    for child in sorted(folder.iterdir()):
        if is_rosbag2_folder(child):
            yield child
        elif child.is_dir():
            yield from _walk(child)
        elif child.suffix in (".bag", ".mcap"):
            yield child


class Recording:
    """One open recording. Use as a context manager."""

    kind: str
    path: Path
    topics: dict[str, TopicInfo]
    metadata: dict[str, str]

    def messages(self, topics: Collection[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time in ns, decoded message) of `topics`, in log-time order."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> "Recording":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_recording(path: Path) -> Recording:
    path = Path(path)
    if path.is_file() and path.suffix == ".mcap":
        return _unreadable_as_input_error(path, lambda: _McapRecording(path))
    if path.suffix == ".bag" or is_rosbag2_folder(path):
        return _unreadable_as_input_error(path, lambda: _RosbagsRecording(path))
    raise BagInputError(path, "not a recording: expected a .bag or .mcap file or a rosbag2 folder")


def _unreadable_as_input_error(path: Path, fn):
    try:
        return fn()
    except BagInputError:
        raise
    except Exception as err:  # noqa: BLE001 - readers raise anything on a damaged file
        raise BagInputError(path, f"cannot read the recording (corrupt or truncated?): {type(err).__name__}: {err}") from err


class _RosbagsRecording(Recording):
    def __init__(self, path: Path):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        if path.suffix == ".bag":
            self.kind, self.metadata, default = ROS1_BAG, {}, Stores.ROS1_NOETIC
        else:
            info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
            storage = info.get("storage_identifier", "sqlite3")
            self.kind = ROSBAG2_MCAP if storage == "mcap" else ROSBAG2_SQLITE3
            self.metadata = {str(k): str(v) for k, v in (info.get("custom_data") or {}).items()}
            default = Stores.ROS2_HUMBLE  # for old bags without embedded message definitions
        self._reader = AnyReader([path], default_typestore=get_typestore(default))
        self._reader.open()
        self.topics = {
            topic: TopicInfo(topic, normalize_msgtype(info.msgtype or "unknown"), info.msgcount)
            for topic, info in self._reader.topics.items()
        }

    def messages(self, topics: Collection[str]) -> Iterator[tuple[str, int, Any]]:
        connections = [c for c in self._reader.connections if c.topic in topics]
        if not connections:
            return
        raw_messages = self._reader.messages(connections=connections)
        while True:
            try:
                connection, log_ns, raw = next(raw_messages)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001
                raise BagInputError(self.path, f"cannot read the recording (corrupt or truncated?): {type(err).__name__}: {err}") from err
            try:
                msg = self._reader.deserialize(raw, connection.msgtype)
            except Exception as err:  # noqa: BLE001
                raise BagInputError(self.path, f"cannot decode a {connection.msgtype} message: {err}", topic=connection.topic) from err
            yield connection.topic, log_ns, msg

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._reader.close()


class _McapRecording(Recording):
    def __init__(self, path: Path):
        from mcap.reader import make_reader
        from mcap_ros1.decoder import DecoderFactory as Ros1Decoders
        from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

        self.path = path
        self._stream = open(path, "rb")
        try:
            self._reader = make_reader(self._stream, decoder_factories=[Ros1Decoders(), Ros2Decoders()])
            profile = self._reader.get_header().profile
            self.kind = MCAP_ROS1 if profile == "ros1" else MCAP_ROS2
            self.topics = self._topics()
            self.metadata = {k: v for record in self._reader.iter_metadata() for k, v in record.metadata.items()}
        except BaseException:
            self._stream.close()
            raise

    def _topics(self) -> dict[str, TopicInfo]:
        summary = self._reader.get_summary()
        counts: dict[int, int] = {}
        if summary is not None and summary.statistics is not None:
            channels, schemas = summary.channels, summary.schemas
            counts = dict(summary.statistics.channel_message_counts)
        else:  # no summary section: scan the file (which also finds a truncated one)
            channels, schemas = {}, {}
            for schema, channel, _ in self._reader.iter_messages(log_time_order=False):
                channels[channel.id] = channel
                if schema is not None:
                    schemas[schema.id] = schema
                counts[channel.id] = counts.get(channel.id, 0) + 1
        topics = {}
        for channel in channels.values():
            schema = schemas.get(channel.schema_id)
            msgtype = normalize_msgtype(schema.name) if schema is not None else "unknown"
            previous = topics.get(channel.topic)
            count = counts.get(channel.id, 0) + (previous.count if previous else 0)
            topics[channel.topic] = TopicInfo(channel.topic, msgtype, count)
        return topics

    def messages(self, topics: Collection[str]) -> Iterator[tuple[str, int, Any]]:
        wanted = [t for t in topics if t in self.topics]
        if not wanted:
            return
        decoded = self._reader.iter_decoded_messages(topics=wanted, log_time_order=True)
        while True:
            try:
                _, channel, message, msg = next(decoded)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001
                raise BagInputError(self.path, f"cannot read or decode the recording (corrupt or truncated?): {type(err).__name__}: {err}") from err
            yield channel.topic, message.log_time, msg

    def close(self) -> None:
        self._stream.close()
