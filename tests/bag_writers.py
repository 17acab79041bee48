"""Synthetic robot recordings, written into every container `dvla-data ingest` reads with the
real writers: `rosbags.rosbag1.Writer` (ROS1 .bag), `rosbags.rosbag2.Writer` (rosbag2 folders,
sqlite3 and mcap storage), `mcap_ros2.writer` (bare ROS2 MCAP) and `mcap.writer` (bare ROS1 MCAP).

A recording is a container-neutral list of messages (`Record`s) whose payloads say what a message
holds; each writer turns them into its own message objects. Payload values encode where they
came from (image stripes = message index, joint positions = message index) so tests can tell
which message a dataset frame took.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT_ARRAY = "std_msgs/msg/Float64MultiArray"
STRING = "std_msgs/msg/String"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"

FRANKA_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
FINGERS = ["panda_finger_joint1", "panda_finger_joint2"]
# The order a driver might publish them in: not the configured order, with extra joints.
PUBLISHED_JOINT_ORDER = ["panda_joint3", "panda_finger_joint1", "panda_joint1", "panda_joint2", "panda_joint7", "panda_joint4", "panda_joint6", "panda_joint5", "panda_finger_joint2"]
BITS = 8  # stripes per image: the message index in binary


# -- payloads --------------------------------------------------------------------------------
@dataclass(frozen=True)
class RawImage:
    encoding: str
    height: int
    width: int
    step: int
    data: bytes

    @classmethod
    def from_rgb(cls, rgb: np.ndarray, encoding: str, pad: int = 0) -> "RawImage":
        """`rgb` (H, W, 3) in the given ROS encoding, each row padded with `pad` bytes."""
        pixels = encode_pixels(rgb, encoding)
        height, width = rgb.shape[:2]
        rows = pixels.reshape(height, -1)
        padded = np.concatenate([rows, np.full((height, pad), 7, np.uint8)], axis=1)
        return cls(encoding, height, width, rows.shape[1] + pad, padded.tobytes())


@dataclass(frozen=True)
class Compressed:
    format: str
    data: bytes

    @classmethod
    def from_rgb(cls, rgb: np.ndarray, fmt: str = "jpeg") -> "Compressed":
        ext = ".jpg" if fmt == "jpeg" else ".png"
        ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpeg" else [])
        assert ok
        return cls(f"rgb8; {fmt} compressed bgr8", buf.tobytes())


@dataclass(frozen=True)
class Joints:
    names: tuple[str, ...]
    positions: tuple[float, ...]


@dataclass(frozen=True)
class FloatArray:
    data: tuple[float, ...]


@dataclass(frozen=True)
class Text:
    data: str


@dataclass(frozen=True)
class Pose:
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # x, y, z, w


MSGTYPES = {RawImage: IMAGE, Compressed: COMPRESSED, Joints: JOINT_STATE, FloatArray: FLOAT_ARRAY, Text: STRING, Pose: POSE_STAMPED}
HAS_HEADER = {IMAGE, COMPRESSED, JOINT_STATE, POSE_STAMPED}


@dataclass(frozen=True)
class Record:
    topic: str
    log_ns: int
    stamp_ns: int  # header stamp (ignored for types without a header)
    payload: object
    index: int  # position among its topic's messages

    @property
    def msgtype(self) -> str:
        return MSGTYPES[type(self.payload)]


@dataclass
class Recording:
    records: list[Record]
    metadata: dict[str, str] = field(default_factory=dict)

    def topics(self) -> dict[str, str]:
        return {r.topic: r.msgtype for r in self.records}

    def of(self, topic: str) -> list[Record]:
        return [r for r in self.records if r.topic == topic]


def encode_pixels(rgb: np.ndarray, encoding: str) -> np.ndarray:
    conversions = {
        "rgb8": lambda x: x,
        "bgr8": lambda x: x[..., ::-1],
        "rgba8": lambda x: np.concatenate([x, np.full(x.shape[:2] + (1,), 255, np.uint8)], axis=2),
        "bgra8": lambda x: np.concatenate([x[..., ::-1], np.full(x.shape[:2] + (1,), 255, np.uint8)], axis=2),
        "mono8": lambda x: cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)[..., None],
    }
    return np.ascontiguousarray(conversions[encoding](rgb))


# -- the Franka recording --------------------------------------------------------------------
CAMERA_COLOURS = {"image": (200, 40, 40), "image2": (40, 190, 60), "wrist_image": (50, 60, 210)}


def coded_image(index: int, colour: tuple[int, int, int], height: int, width: int) -> np.ndarray:
    """Top half: `index` in binary as BITS vertical stripes (white = 1); bottom half: `colour`."""
    image = np.empty((height, width, 3), np.uint8)
    image[height // 2 :] = colour
    bits = [(index >> (BITS - 1 - b)) & 1 for b in range(BITS)]
    stripe = width // BITS
    for b, bit in enumerate(bits):
        image[: height // 2, b * stripe : (b + 1) * stripe] = 235 if bit else 20
    image[: height // 2, BITS * stripe :] = 20
    return image


def read_code(image: np.ndarray) -> int:
    """The index `coded_image` wrote, read from a (possibly resized, compressed) image."""
    height, width = image.shape[:2]
    stripe = width / BITS
    top = image[: height // 2].mean(axis=(0, 2))
    value = 0
    for b in range(BITS):
        centre = top[int(b * stripe + stripe * 0.3) : int(b * stripe + stripe * 0.7)].mean()
        value = (value << 1) | int(centre > 128)
    return value


def joint_positions(index: int) -> dict[str, float]:
    """Joint `panda_jointJ` of message `index` is index / 100 + J; fingers 0.04 - index / 10000."""
    values = {name: index / 100 + j for j, name in enumerate(FRANKA_JOINTS, start=1)}
    values.update({name: 0.04 - index / 10000 for name in FINGERS})
    return values


@dataclass(frozen=True)
class StreamSpec:
    topic: str
    rate: float
    start: float  # seconds after the recording start
    make: Callable[[int], object]
    jitter_ms: float = 2.0
    dropped: tuple[int, ...] = ()  # message indices never published


def franka_streams(camera_size: tuple[int, int] = (72, 96), drop: int | None = 41) -> list[StreamSpec]:
    """Two ZED cameras at 30 Hz (left raw bgra8, right JPEG), a RealSense wrist camera at 15 Hz
    (rgb8 with padded rows), joint states at 100 Hz, gripper at 10 Hz; message `drop` of the
    left camera is missing."""
    h, w = camera_size
    return [
        StreamSpec("/zed_left/image_raw", 30, 0.05, lambda k: RawImage.from_rgb(coded_image(k, CAMERA_COLOURS["image"], h, w), "bgra8"),
                   dropped=() if drop is None else (drop,)),
        StreamSpec("/zed_right/image_raw/compressed", 30, 0.06, lambda k: Compressed.from_rgb(coded_image(k, CAMERA_COLOURS["image2"], h, w))),
        StreamSpec("/wrist/color/image_raw", 15, 0.11, lambda k: RawImage.from_rgb(coded_image(k, CAMERA_COLOURS["wrist_image"], h, w), "rgb8", pad=8)),
        StreamSpec("/franka/joint_states", 100, 0.0, lambda k: Joints(tuple(PUBLISHED_JOINT_ORDER), tuple(joint_positions(k)[n] for n in PUBLISHED_JOINT_ORDER))),
        StreamSpec("/franka/gripper/joint_states", 10, 0.02, lambda k: Joints(tuple(FINGERS), tuple(joint_positions(k)[n] for n in FINGERS))),
    ]


def synthetic_recording(
    streams: Sequence[StreamSpec], duration: float, *, seed: int = 0, start_ns: int = 1_700_000_000_000_000_000, task: str | None = None
) -> Recording:
    """Messages of every stream: header stamp = nominal time + jitter, logged 3-12 ms later."""
    rng = np.random.default_rng(seed)
    records = []
    for spec in streams:
        count = int((duration - spec.start) * spec.rate)
        nominal = start_ns + np.round((spec.start + np.arange(count) / spec.rate) * 1e9).astype(np.int64)
        stamps = nominal + np.round(rng.uniform(-spec.jitter_ms, spec.jitter_ms, count) * 1e6).astype(np.int64)
        delays = np.round(rng.uniform(3, 12, count) * 1e6).astype(np.int64)
        for k in range(count):
            if k not in spec.dropped:
                records.append(Record(spec.topic, int(stamps[k] + delays[k]), int(stamps[k]), spec.make(k), k))
    records.sort(key=lambda r: (r.log_ns, r.topic))
    return Recording(records, {"task": task} if task else {})


# -- writers ---------------------------------------------------------------------------------
def _rosbags_message(typestore, record: Record, ros1: bool):
    types = typestore.types
    sec, nanosec = divmod(record.stamp_ns, 1_000_000_000)
    stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    if ros1:
        header = types["std_msgs/msg/Header"](seq=record.index, stamp=stamp, frame_id="")
    else:
        header = types["std_msgs/msg/Header"](stamp=stamp, frame_id="")
    p = record.payload
    if isinstance(p, RawImage):
        return types[IMAGE](header=header, height=p.height, width=p.width, encoding=p.encoding, is_bigendian=0, step=p.step, data=np.frombuffer(p.data, np.uint8))
    if isinstance(p, Compressed):
        return types[COMPRESSED](header=header, format=p.format, data=np.frombuffer(p.data, np.uint8))
    if isinstance(p, Joints):
        empty = np.zeros(0, np.float64)
        return types[JOINT_STATE](header=header, name=list(p.names), position=np.asarray(p.positions, np.float64), velocity=empty, effort=empty)
    if isinstance(p, FloatArray):
        layout = types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        return types[FLOAT_ARRAY](layout=layout, data=np.asarray(p.data, np.float64))
    if isinstance(p, Text):
        return types[STRING](data=p.data)
    if isinstance(p, Pose):
        point = types["geometry_msgs/msg/Point"](*p.position)
        quat = types["geometry_msgs/msg/Quaternion"](*p.orientation)
        return types[POSE_STAMPED](header=header, pose=types["geometry_msgs/msg/Pose"](position=point, orientation=quat))
    raise TypeError(type(p))


def write_ros1_bag(recording: Recording, path: Path) -> Path:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as writer:
        connections = {topic: writer.add_connection(topic, msgtype, typestore=typestore) for topic, msgtype in recording.topics().items()}
        for r in recording.records:
            writer.write(connections[r.topic], r.log_ns, typestore.serialize_ros1(_rosbags_message(typestore, r, ros1=True), r.msgtype))
    return path


def write_rosbag2(recording: Recording, path: Path, storage: str = "sqlite3") -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        for key, value in recording.metadata.items():
            writer.set_custom_data(key, value)
        connections = {topic: writer.add_connection(topic, msgtype, typestore=typestore) for topic, msgtype in recording.topics().items()}
        for r in recording.records:
            writer.write(connections[r.topic], r.log_ns, typestore.serialize_cdr(_rosbags_message(typestore, r, ros1=False), r.msgtype))
    return path


def _ros2_dict(record: Record) -> dict:
    sec, nanosec = divmod(record.stamp_ns, 1_000_000_000)
    header = {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": ""}
    p = record.payload
    if isinstance(p, RawImage):
        return {"header": header, "height": p.height, "width": p.width, "encoding": p.encoding, "is_bigendian": 0, "step": p.step, "data": p.data}
    if isinstance(p, Compressed):
        return {"header": header, "format": p.format, "data": p.data}
    if isinstance(p, Joints):
        return {"header": header, "name": list(p.names), "position": list(p.positions), "velocity": [], "effort": []}
    if isinstance(p, FloatArray):
        return {"layout": {"dim": [], "data_offset": 0}, "data": list(p.data)}
    if isinstance(p, Text):
        return {"data": p.data}
    if isinstance(p, Pose):
        x, y, z = p.position
        qx, qy, qz, qw = p.orientation
        return {"header": header, "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}}
    raise TypeError(type(p))


def write_mcap_ros2(recording: Recording, path: Path) -> Path:
    """A bare MCAP file, ROS2 profile (CDR), written with `mcap_ros2.writer`."""
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    with open(path, "wb") as stream:
        writer = Writer(stream)
        for key, value in recording.metadata.items():
            writer.add_metadata("recording", {key: value})
        schemas = {msgtype: writer.register_msgdef(msgtype, typestore.generate_msgdef(msgtype, ros_version=2)[0]) for msgtype in set(recording.topics().values())}
        for r in recording.records:
            writer.write_message(r.topic, schemas[r.msgtype], _ros2_dict(r), log_time=r.log_ns, publish_time=r.log_ns, sequence=r.index)
        writer.finish()
    return path


def write_mcap_ros1(recording: Recording, path: Path) -> Path:
    """A bare MCAP file, ROS1 profile, written with `mcap.writer` (messages serialised by rosbags)."""
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS1_NOETIC)
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros1", library="dvla-data tests")
        for key, value in recording.metadata.items():
            writer.add_metadata("recording", {key: value})
        channels = {}
        for topic, msgtype in recording.topics().items():
            ros1_name = msgtype.replace("/msg/", "/")
            schema = writer.register_schema(ros1_name, "ros1msg", typestore.generate_msgdef(msgtype)[0].encode())
            channels[topic] = writer.register_channel(topic, "ros1", schema)
        for r in recording.records:
            data = typestore.serialize_ros1(_rosbags_message(typestore, r, ros1=True), r.msgtype)
            writer.add_message(channels[r.topic], log_time=r.log_ns, data=bytes(data), publish_time=r.log_ns, sequence=r.index)
        writer.finish()
    return path


CONTAINERS = {
    "ros1_bag": lambda rec, folder: write_ros1_bag(rec, folder / "recording.bag"),
    "rosbag2_sqlite3": lambda rec, folder: write_rosbag2(rec, folder / "recording_sqlite3", "sqlite3"),
    "rosbag2_mcap": lambda rec, folder: write_rosbag2(rec, folder / "recording_mcap", "mcap"),
    "mcap_ros2": lambda rec, folder: write_mcap_ros2(rec, folder / "recording_ros2.mcap"),
    "mcap_ros1": lambda rec, folder: write_mcap_ros1(rec, folder / "recording_ros1.mcap"),
}


def write_all_containers(recording: Recording, folder: Path) -> dict[str, Path]:
    """The same recording in every container; {container name: path}."""
    folder.mkdir(parents=True, exist_ok=True)
    return {name: write(recording, folder) for name, write in CONTAINERS.items()}
