"""ingest: real bag files (ROS1, rosbag2 sqlite3 / mcap, bare MCAP) written by the real writers
(tests/bag_writers.py) into LeRobot datasets, checked against an independent as-of computation."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import yaml

from dvla_data import lerobot_io
from dvla_data.reports import validate_report
from dvla_data.sources.bags import BagInputError, find_recordings, open_recording
from dvla_data.sources.ros_messages import image_rgb, resize_rgb
from dvla_data.stages.ingest import IngestConfig, IngestConfigError, IngestStage
from tests import bag_writers as bw

REPO = Path(__file__).resolve().parents[1]
FRANKA_CONFIG = REPO / "pipelines" / "franka_ingest.yaml"
CLI = [sys.executable, "-m", "dvla_data.cli"]
DURATION = 4.0
CAMERAS = {
    "observation.images.image": "/zed_left/image_raw",
    "observation.images.image2": "/zed_right/image_raw/compressed",
    "observation.images.wrist_image": "/wrist/color/image_raw",
}
JOINTS_TOPIC, GRIPPER_TOPIC = "/franka/joint_states", "/franka/gripper/joint_states"
TASK = "put the cup on the rack"


class InterruptedExecutor:
    """Runs `stop_after` jobs in this process, then stops as if the run were killed."""

    def __init__(self, stop_after: int):
        self.stop_after = stop_after

    def run(self, fn, jobs, poll=None):
        for done, job in enumerate(jobs):
            if done == self.stop_after:
                raise KeyboardInterrupt
            yield job, fn(job)


def franka_mapping(**changes) -> dict:
    return {**yaml.safe_load(FRANKA_CONFIG.read_text()), **changes}


def config(paths, out, workers=1, **changes) -> IngestConfig:
    return IngestConfig.from_mapping(franka_mapping(**changes), paths=list(paths), out=out, workers=workers)


# -- the independent as-of computation --------------------------------------------------------
def expected_frames(recording: bw.Recording, fps: int, time: str = "header", topics: dict[str, str] | None = None) -> list[dict]:
    """Frames the ingest must write, by brute force: for every frame time, each stream's latest
    message at or before it (a later-read one on equal stamps), fresh if at most 1.5 median
    intervals old; a frame needs every stream fresh, and a fresh state at the next frame time."""
    topics = topics or {**CAMERAS, "state": JOINTS_TOPIC, "gripper": GRIPPER_TOPIC}
    stamps = {name: [(r.stamp_ns if time == "header" else r.log_ns, r.index) for r in recording.of(topic)] for name, topic in topics.items()}
    max_age = {}
    for name, messages in stamps.items():
        ordered = sorted(s for s, _ in messages)
        max_age[name] = 1.5 * statistics.median([b - a for a, b in zip(ordered, ordered[1:]) if b > a])
    start = max(min(s for s, _ in m) for m in stamps.values())
    end = min(max(s for s, _ in m) for m in stamps.values())
    times = []
    while start + len(times) * 1_000_000_000 // fps <= end:
        times.append(start + len(times) * 1_000_000_000 // fps)

    def latest(name, t):
        best = None
        for stamp, index in stamps[name]:
            if stamp <= t and (best is None or stamp >= best[0]):
                best = (stamp, index)
        return best if best is not None and t - best[0] <= max_age[name] else None

    frames = []
    for k, t in enumerate(times):
        chosen = {name: latest(name, t) for name in topics}
        following = {name: latest(name, times[k + 1]) for name in ("state", "gripper")} if k + 1 < len(times) else {}
        fresh = all(chosen.values()) and len(following) == 2 and all(following.values())
        frames.append({"time": t, "kept": fresh, "chosen": chosen, "next": following})
    return frames


def state_of(joint_index: int, gripper_index: int) -> np.ndarray:
    joints = bw.joint_positions(joint_index)
    fingers = bw.joint_positions(gripper_index)
    return np.asarray([joints[j] for j in bw.FRANKA_JOINTS] + [2.0 * fingers["panda_finger_joint1"]], np.float32)


def decoded_videos(root: Path) -> dict[str, np.ndarray]:
    """Every frame of every camera feature, in dataset order, decoded straight from the mp4s."""
    out = {}
    for feature in CAMERAS:
        frames = []
        for path in sorted((root / "videos" / feature).glob("chunk-*/file-*.mp4")):
            with av.open(str(path)) as container:
                frames.extend(frame.to_ndarray(format="rgb24") for frame in container.decode(video=0))
        out[feature] = np.stack(frames)
    return out


def episode_slices(columns: dict[str, np.ndarray]) -> list[slice]:
    episodes = columns["episode_index"]
    bounds = [0, *(np.flatnonzero(np.diff(episodes)) + 1).tolist(), len(episodes)]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


# -- fixtures ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def franka_recording() -> bw.Recording:
    return bw.synthetic_recording(bw.franka_streams(), DURATION, task=TASK)


@pytest.fixture(scope="module")
def containers(franka_recording, tmp_path_factory) -> dict[str, Path]:
    return bw.write_all_containers(franka_recording, tmp_path_factory.mktemp("bags"))


@pytest.fixture(scope="module")
def ingested(containers, tmp_path_factory):
    """The same recording in every container, ingested in one run (one episode each)."""
    out = tmp_path_factory.mktemp("ingest") / "franka"
    outcome = IngestStage(config(containers.values(), out)).run()
    assert outcome.ok, outcome.errors
    return outcome


# -- tests ------------------------------------------------------------------------------------
def test_every_container_ingests_into_equal_frames(ingested, containers):
    info = lerobot_io.read_info(ingested.out)
    assert info["total_episodes"] == len(containers) and info["fps"] == 15 and info["robot_type"] == "franka"
    assert info["features"]["observation.state"]["names"] == bw.FRANKA_JOINTS + ["gripper_width"]
    assert info["features"]["observation.images.image"]["shape"] == [256, 256, 3]
    kinds = [f["kind"] for f in ingested.report["files"]]
    assert kinds == ["ros1-bag", "rosbag2-sqlite3", "rosbag2-mcap", "mcap-ros2", "mcap-ros1"]
    columns = lerobot_io.read_columns(ingested.out, ["observation.state", "action", "source_time_ns"])
    videos = decoded_videos(ingested.out)
    slices = episode_slices(columns)
    assert len(slices) == len(containers)
    first = slices[0]
    for other in slices[1:]:
        for key in ("observation.state", "action", "source_time_ns"):
            np.testing.assert_array_equal(columns[key][other], columns[key][first])
        for feature in CAMERAS:
            np.testing.assert_array_equal(videos[feature][other], videos[feature][first])
    messages = [f["messages"] for f in ingested.report["files"]]
    assert all(m == messages[0] for m in messages)
    assert messages[0]["/zed_left/image_raw"] == 117  # 118 in 3.95 s at 30 Hz, one dropped


def test_chosen_samples_match_an_independent_as_of_computation(ingested, franka_recording):
    expected = expected_frames(franka_recording, fps=15)
    kept = [f for f in expected if f["kept"]]
    columns = lerobot_io.read_columns(ingested.out, ["observation.state", "action", "source_time_ns"])
    episode = episode_slices(columns)[0]
    assert columns["source_time_ns"][episode].ravel().tolist() == [f["time"] for f in kept]
    want_state = np.stack([state_of(f["chosen"]["state"][1], f["chosen"]["gripper"][1]) for f in kept])
    want_action = np.stack([state_of(f["next"]["state"][1], f["next"]["gripper"][1]) for f in kept])
    np.testing.assert_array_equal(columns["observation.state"][episode], want_state)
    np.testing.assert_array_equal(columns["action"][episode], want_action)
    videos = decoded_videos(ingested.out)
    for feature in CAMERAS:
        codes = [bw.read_code(image) for image in videos[feature][episode]]
        assert codes == [f["chosen"][feature][1] for f in kept], feature
        # RGB order survives decoding, resizing and video encoding: the bottom half's colour.
        colour = videos[feature][episode][:, 200:250, 50:200].reshape(-1, 3).mean(axis=0)
        np.testing.assert_allclose(colour, bw.CAMERA_COLOURS[feature.split(".")[-1]], atol=6)


def test_dropped_frames_are_the_expected_ones(ingested, franka_recording):
    expected = expected_frames(franka_recording, fps=15)
    dropped = [f for f in expected if not f["kept"]]
    stale_left = [f for f in dropped if f["chosen"]["observation.images.image"] is None]
    # The missing left-camera message leaves one frame without a fresh image; the last frame
    # has no next state for its action.
    assert len(stale_left) == 1 and dropped[-1] is expected[-1] and len(dropped) == 2
    report = ingested.report["files"][0]
    assert report["clock_frames"] == len(expected) and report["frames"] == len(expected) - 2
    assert report["dropped"] == {
        "total": 2,
        "reasons": {"stale observation.images.image": 1, "stale observation.images.image2": 0, "stale observation.images.wrist_image": 0,
                    "stale state": 0, "stale gripper": 0, "no_next_state": 1},
    }
    times = lerobot_io.read_columns(ingested.out, ["source_time_ns"])["source_time_ns"].ravel()
    assert stale_left[0]["time"] not in times
    streams = {s["name"]: s for s in report["streams"]}
    assert streams["observation.images.image"]["rate_hz"] == pytest.approx(30, rel=0.02)
    assert streams["gripper"]["max_age_ms"] == pytest.approx(150, rel=0.03)
    assert streams["state"]["skew_ms"]["max"] <= streams["state"]["max_age_ms"]


def test_report_and_metadata(ingested, containers):
    report = lerobot_io.read_meta_json(ingested.out, "ingest_report")
    validate_report(report, "ingest_report")
    assert report["totals"]["files"] == report["totals"]["ok"] == len(containers)
    dataset = lerobot_io.read_meta_json(ingested.out, "dataset")
    assert dataset["action"]["source"] == "derived" and "next frame" in dataset["action"]["description"]
    assert dataset["action"]["names"] == [f"next.{n}" for n in bw.FRANKA_JOINTS + ["gripper_width"]]
    assert dataset["cameras"] == CAMERAS
    episodes = lerobot_io.read_meta_json(ingested.out, "episodes")
    assert [Path(e["source_file"]) for e in episodes] == [p.absolute() for p in containers.values()]
    assert all(e["task"] == TASK for e in episodes)


def test_dataset_loads_in_lerobot(ingested, franka_recording):
    kept = [f for f in expected_frames(franka_recording, fps=15) if f["kept"]]
    dataset = lerobot_io.load_dataset(ingested.out)
    assert dataset.num_episodes == 5 and dataset.meta.video_keys == list(CAMERAS)
    item = dataset[3]
    assert item["task"] == TASK and tuple(item["observation.images.wrist_image"].shape) == (3, 256, 256)
    frame = (item["observation.images.image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    assert bw.read_code(frame) == kept[3]["chosen"]["observation.images.image"][1]


def test_workers_do_not_change_the_output(ingested, containers, tmp_path):
    outcome = IngestStage(config(containers.values(), tmp_path / "two_workers", workers=2)).run()
    assert outcome.ok
    for name in ("data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet", "meta/info.json", "meta/dvla/episodes.json",
                 *(f"videos/{feature}/chunk-000/file-000.mp4" for feature in CAMERAS)):
        assert (outcome.out / name).read_bytes() == (ingested.out / name).read_bytes(), name


def test_log_times_instead_of_header_stamps(containers, franka_recording, tmp_path):
    outcome = IngestStage(config([containers["rosbag2_sqlite3"]], tmp_path / "log", time="log", task="the config's task")).run()
    assert outcome.ok
    assert outcome.report["files"][0]["task"] == TASK  # the bag's own `task` metadata wins over the config's
    kept = [f for f in expected_frames(franka_recording, fps=15, time="log") if f["kept"]]
    columns = lerobot_io.read_columns(outcome.out, ["observation.state", "source_time_ns"])
    assert columns["source_time_ns"].ravel().tolist() == [f["time"] for f in kept]
    np.testing.assert_array_equal(columns["observation.state"], np.stack([state_of(f["chosen"]["state"][1], f["chosen"]["gripper"][1]) for f in kept]))
    assert {s["time"] for s in outcome.report["files"][0]["streams"]} == {"log"}


ENCODING_TOPICS = {
    "/rgb8": lambda rgb: bw.RawImage.from_rgb(rgb, "rgb8"),
    "/bgr8": lambda rgb: bw.RawImage.from_rgb(rgb, "bgr8"),
    "/rgba8": lambda rgb: bw.RawImage.from_rgb(rgb, "rgba8"),
    "/bgra8": lambda rgb: bw.RawImage.from_rgb(rgb, "bgra8"),
    "/mono8": lambda rgb: bw.RawImage.from_rgb(rgb, "mono8"),
    "/rgb8_padded": lambda rgb: bw.RawImage.from_rgb(rgb, "rgb8", pad=13),
    "/bgra8_padded": lambda rgb: bw.RawImage.from_rgb(rgb, "bgra8", pad=4),
    "/mono8_padded": lambda rgb: bw.RawImage.from_rgb(rgb, "mono8", pad=3),
    "/png": lambda rgb: bw.Compressed.from_rgb(rgb, "png"),
    "/jpeg": lambda rgb: bw.Compressed.from_rgb(rgb, "jpeg"),
}


def test_images_decode_to_the_right_pixels(tmp_path):
    rng = np.random.default_rng(1)
    # An odd-sized picture with distinct channels, so a swapped channel or a misread row shows.
    yy, xx = np.mgrid[0:37, 0:53]
    rgb = np.stack([xx * 4, yy * 6, (xx + yy) * 2], axis=2).clip(0, 255).astype(np.uint8)
    rgb[::5, ::7] = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)
    records = [bw.Record(topic, 1_700_000_000_000_000_000 + i, 1_700_000_000_000_000_000 + i, make(rgb), 0) for i, (topic, make) in enumerate(ENCODING_TOPICS.items())]
    paths = bw.write_all_containers(bw.Recording(records), tmp_path)
    gray = cv2.cvtColor(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
    for container, path in paths.items():
        with open_recording(path) as recording:
            decoded = {topic: image_rgb(msg, recording.topics[topic].msgtype) for topic, _, msg in recording.messages(list(ENCODING_TOPICS))}
        assert set(decoded) == set(ENCODING_TOPICS), container
        for topic, image in decoded.items():
            want = gray if topic.startswith("/mono8") else rgb
            if topic == "/jpeg":  # lossy: what OpenCV decodes from the bytes, close to the original
                jpeg = np.frombuffer(ENCODING_TOPICS[topic](rgb).data, np.uint8)
                np.testing.assert_array_equal(image, cv2.cvtColor(cv2.imdecode(jpeg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
                assert np.abs(image.astype(int) - want).mean() < 8, container
            else:
                np.testing.assert_array_equal(image, want, err_msg=f"{container} {topic}")


def test_resize_modes_keep_rgb_and_aspect():
    image = np.zeros((100, 200, 3), np.uint8)
    image[:, :100] = (255, 0, 0)
    image[:, 100:] = (0, 0, 255)
    stretched = resize_rgb(image, 64, 64)
    assert stretched.shape == (64, 64, 3) and tuple(stretched[32, 5]) == (255, 0, 0) and tuple(stretched[32, 60]) == (0, 0, 255)
    padded = resize_rgb(image, 64, 64, "pad")
    assert tuple(padded[2, 32]) == (0, 0, 0) and tuple(padded[32, 5]) == (255, 0, 0)  # 32-row picture, borders above
    cropped = resize_rgb(image, 64, 64, "crop")
    assert tuple(cropped[32, 5]) == (255, 0, 0) and tuple(cropped[32, 60]) == (0, 0, 255) and cropped[2, 32].any()


def bad_recordings(folder: Path) -> dict[str, Path]:
    """One good recording and one of each kind of bad input, in assorted containers."""
    folder.mkdir(parents=True)
    good = bw.synthetic_recording(bw.franka_streams(drop=None), 2.0)
    paths = {"good": bw.write_ros1_bag(good, folder / "good.bag")}
    truncated = bw.write_ros1_bag(good, folder / "truncated.bag")
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size * 6 // 10])
    paths["truncated"] = truncated
    paths["truncated_mcap"] = bw.write_mcap_ros2(good, folder / "truncated.mcap")
    paths["truncated_mcap"].write_bytes(paths["truncated_mcap"].read_bytes()[:-5000])
    streams = bw.franka_streams(drop=None)
    wrong_type = [s if s.topic != "/wrist/color/image_raw" else bw.StreamSpec(s.topic, s.rate, s.start, lambda k: bw.Text(f"frame {k}")) for s in streams]
    paths["unknown_type"] = bw.write_rosbag2(bw.synthetic_recording(wrong_type, 2.0), folder / "unknown_type", "sqlite3")
    no_gripper = [s for s in streams if s.topic != GRIPPER_TOPIC]
    paths["missing_topic"] = bw.write_mcap_ros2(bw.synthetic_recording(no_gripper, 2.0), folder / "missing_topic.mcap")
    names = [n for n in bw.PUBLISHED_JOINT_ORDER if n != "panda_joint4"]
    no_joint4 = [s if s.topic != JOINTS_TOPIC else bw.StreamSpec(s.topic, s.rate, s.start, lambda k: bw.Joints(tuple(names), tuple(bw.joint_positions(k)[n] for n in names))) for s in streams]
    paths["missing_joint"] = bw.write_rosbag2(bw.synthetic_recording(no_joint4, 2.0), folder / "missing_joint", "mcap")
    return paths


def test_bad_input_is_named_and_the_other_files_go_on(tmp_path):
    paths = bad_recordings(tmp_path / "bags")
    out = tmp_path / "out" / "franka"
    result = subprocess.run([*CLI, "ingest", str(tmp_path / "bags"), "--config", str(FRANKA_CONFIG), "--out", str(out), "--workers", "2"],
                            capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 1, result.stderr
    report = lerobot_io.read_meta_json(out, "ingest_report")
    errors = {Path(e["path"]).name: e for e in report["errors"]}
    assert set(errors) == {p.name for name, p in paths.items() if name != "good"}
    assert "corrupt or truncated" in errors["truncated.bag"]["error"]
    assert "corrupt or truncated" in errors["truncated.mcap"]["error"]
    wrong = errors["unknown_type"]
    assert (wrong["topic"], wrong["field"]) == ("/wrist/color/image_raw", "msgtype") and "std_msgs/msg/String" in wrong["error"]
    missing = errors["missing_topic.mcap"]
    assert (missing["topic"], missing["field"]) == (GRIPPER_TOPIC, "gripper.topic") and "missing" in missing["error"]
    joint = errors["missing_joint"]
    assert (joint["topic"], joint["field"]) == (JOINTS_TOPIC, "name") and "panda_joint4" in joint["error"]
    # Each error is printed naming file, topic and field; the table lists every file.
    assert f"{paths['missing_joint']} topic {JOINTS_TOPIC} field name: message 0: joint panda_joint4 not in the message" in result.stderr
    for path in paths.values():
        assert path.name in result.stderr
    # Only the good recording is in the dataset; no staging or partial output is left.
    info = lerobot_io.read_info(out)
    assert info["total_episodes"] == 1 and lerobot_io.read_meta_json(out, "episodes")[0]["source_file"] == str(paths["good"])
    assert sorted(p.name for p in out.parent.iterdir()) == ["franka"]


def test_all_bad_writes_nothing(tmp_path):
    paths = bad_recordings(tmp_path / "bags")
    del paths["good"]
    outcome = IngestStage(config(paths.values(), tmp_path / "out" / "franka")).run()
    assert outcome.out is None and len(outcome.errors) == len(paths)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_usage_errors_exit_2(tmp_path, containers):
    bad_config = tmp_path / "bad.yaml"
    mapping = franka_mapping()
    del mapping["state"]["joints"]
    bad_config.write_text(yaml.safe_dump(mapping))
    result = subprocess.run([*CLI, "ingest", str(containers["ros1_bag"]), "--config", str(bad_config), "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert result.returncode == 2 and "bad.yaml: config state: 'joints' is a required property" in result.stderr
    result = subprocess.run([*CLI, "ingest", str(tmp_path / "nothing.bag"), "--config", str(FRANKA_CONFIG), "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert result.returncode == 2 and "nothing.bag: no such file or folder" in result.stderr
    (tmp_path / "exists").mkdir()
    result = subprocess.run([*CLI, "ingest", str(containers["ros1_bag"]), "--config", str(FRANKA_CONFIG), "--out", str(tmp_path / "exists")], capture_output=True, text=True)
    assert result.returncode == 2 and "already exists" in result.stderr
    assert not (tmp_path / "o").exists()
    with pytest.raises(IngestConfigError, match="config cameras.observation.images.image: 'topic' is a required property"):
        IngestConfig.from_mapping(franka_mapping(cameras={"observation.images.image": {}}))
    with pytest.raises(BagInputError, match="no recordings"):
        find_recordings([tmp_path / "exists"])


def test_resume_continues_without_redoing_or_duplicating(containers, tmp_path):
    paths = [containers["ros1_bag"], containers["mcap_ros2"]]
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        IngestStage(config(paths, out)).run(executor=InterruptedExecutor(stop_after=1))
    assert not out.exists()
    first_result = out.with_name("resumed.dvla-partial") / "results" / "000000.json"
    written = first_result.read_text()
    with pytest.raises(lerobot_io.OutputExistsError, match="--resume"):
        IngestStage(config(paths, out)).run()
    other_settings = IngestConfig.from_mapping(franka_mapping(fps=10), paths=paths[:1], out=out, resume=True)
    with pytest.raises(ValueError, match=r"other settings \(config\.fps, paths\); use --overwrite"):
        IngestStage(other_settings).run()
    assert first_result.read_text() == written
    resumed = IngestConfig.from_mapping(franka_mapping(), paths=paths, out=out, resume=True)
    outcome = IngestStage(resumed).run()
    assert outcome.ok and lerobot_io.read_info(out)["total_episodes"] == 2
    assert outcome.report["files"][0]["seconds"] == json.loads(written)["seconds"]  # not redone
    assert not out.with_name("resumed.dvla-partial").exists()


def test_action_topic_marker_split_gap_split_and_sidecar_task(tmp_path):
    """A Cartesian command topic as the action, episodes split at a marker message and at a
    camera outage, the task from a sidecar file."""
    outage = range(int(2.6 * 30), int(3.2 * 30))  # every camera silent from 2.6 s to 3.2 s
    streams = []
    for s in bw.franka_streams(drop=None):
        if s.topic in CAMERAS.values():
            s = bw.StreamSpec(s.topic, s.rate, s.start, s.make, dropped=tuple(k for k in range(200) if k * 30 / s.rate in outage))
        streams.append(s)
    streams.append(bw.StreamSpec("/franka/cartesian_command", 50, 0.0, lambda k: bw.Pose((0.3 + k / 1000, 0.0, 0.5), (0.0, 1.0, 0.0, 0.0))))
    streams.append(bw.StreamSpec("/episode_start", 1, 1.5, lambda k: bw.Text("start"), jitter_ms=0))
    recording = bw.synthetic_recording(streams, 4.0)
    path = bw.write_rosbag2(recording, tmp_path / "session", "mcap")
    (tmp_path / "session.task.txt").write_text("wipe the table\n")
    cfg = config([path], tmp_path / "out", task=None, action={"topic": "/franka/cartesian_command", "field": "pose"},
                 split={"topic": "/episode_start", "time": "log", "gap": 0.3})
    outcome = IngestStage(cfg).run()
    assert outcome.ok, outcome.errors
    info = lerobot_io.read_info(outcome.out)
    assert info["features"]["action"]["names"] == ["pose.position.x", "pose.position.y", "pose.position.z",
                                                    "pose.orientation.x", "pose.orientation.y", "pose.orientation.z", "pose.orientation.w"]
    columns = lerobot_io.read_columns(outcome.out, ["action", "source_time_ns"])
    times = columns["source_time_ns"].ravel()
    commands = [(r.stamp_ns, r.index) for r in recording.of("/franka/cartesian_command")]
    want_x = [0.3 + max((s, i) for s, i in commands if s <= t)[1] / 1000 for t in times]
    np.testing.assert_allclose(columns["action"][:, 0], want_x, rtol=1e-6)
    markers = [r.log_ns for r in recording.of("/episode_start")]
    episodes = lerobot_io.read_meta_json(outcome.out, "episodes")
    starts = [e["start_ns"] for e in episodes]
    # Episodes: before the first marker, from it until the outage, after the outage (the
    # second marker at 2.5 s starts the one before the outage).
    assert len(episodes) == 4 and all(e["task"] == "wipe the table" for e in episodes)
    assert starts[1] >= markers[0] > episodes[0]["end_ns"] and starts[2] >= markers[1] > episodes[1]["end_ns"]
    assert starts[3] - episodes[2]["end_ns"] > 0.3e9
    frames = [e["frames"] for e in episodes]
    assert sum(frames) == len(times) and info["total_episodes"] == 4


def test_subgoals_and_annotate_run_on_an_ingested_dataset(ingested, tmp_path):
    from dvla_data.datasets import SubgoalFrameDataset
    from dvla_data.stages.annotate import AnnotateConfig, AnnotateStage
    from dvla_data.stages.subgoals import SubgoalConfig, SubgoalStage

    subgoals = SubgoalStage(SubgoalConfig(dataset=ingested.out, chunk=50, out=tmp_path / "subgoals")).run()
    columns = lerobot_io.read_columns(subgoals.out, ["subgoal_index", "subgoal_offset"])
    last = {e: f.max() for e, f in ((e, columns["frame_index"][columns["episode_index"] == e]) for e in np.unique(columns["episode_index"]))}
    want = np.minimum(columns["frame_index"] + columns["subgoal_offset"], [last[e] for e in columns["episode_index"]])
    np.testing.assert_array_equal(columns["subgoal_index"].ravel(), want.ravel())
    assert 45 <= columns["subgoal_offset"][columns["frame_index"] == 0].min() <= 55  # C = 50: k in [45, 55]
    item = SubgoalFrameDataset(subgoals.out)[0]
    assert tuple(item["subgoal_image"].shape) == (3, 256, 256)

    annotated = AnnotateStage(AnnotateConfig(dataset=subgoals.out, labeler="heuristic", out=tmp_path / "annotated")).run()
    assert annotated.ok
    reasoning = lerobot_io.read_columns(annotated.out, ["reasoning"])["reasoning"]
    assert len(reasoning) == lerobot_io.read_info(ingested.out)["total_frames"] and all(reasoning)
    assert lerobot_io.load_dataset(annotated.out).num_episodes == 5


def test_header_stamps_out_of_order_still_take_the_latest_sample(tmp_path):
    """Wrist messages logged in another order than their stamps: the first pass decides the
    messages every frame takes before any image is read, so the result is still exactly as-of."""
    import dataclasses

    recording = bw.synthetic_recording(bw.franka_streams(drop=None), 3.0, seed=3)
    wrist = [i for i, r in enumerate(recording.records) if r.topic == CAMERAS["observation.images.wrist_image"]]
    for a, b in ((wrist[10], wrist[11]), (wrist[20], wrist[21])):  # swap the stamps, keep the log order
        first, second = recording.records[a], recording.records[b]
        recording.records[a], recording.records[b] = dataclasses.replace(first, stamp_ns=second.stamp_ns), dataclasses.replace(second, stamp_ns=first.stamp_ns)
    path = bw.write_rosbag2(recording, tmp_path / "reordered", "sqlite3")
    outcome = IngestStage(config([path], tmp_path / "out")).run()
    assert outcome.ok, outcome.errors
    kept = [f for f in expected_frames(recording, fps=15) if f["kept"]]
    chosen = [f["chosen"]["observation.images.wrist_image"][1] for f in kept]
    assert 10 in chosen or 11 in chosen
    times = lerobot_io.read_columns(outcome.out, ["source_time_ns"])["source_time_ns"].ravel()
    assert times.tolist() == [f["time"] for f in kept]
    assert [bw.read_code(image) for image in decoded_videos(outcome.out)["observation.images.wrist_image"]] == chosen


@pytest.mark.parametrize("wrist_logged_late_s", [0.0, 4.0])
def test_images_stream_through_a_bounded_window(tmp_path, wrist_logged_late_s):
    """The writer gets each camera's images in frame order while decoding runs at most a window
    ahead, so memory does not grow with the recording; a camera logged seconds late (header
    time) makes the window stretch rather than wait forever."""
    import dataclasses

    from dvla_data.stages.ingest import SOURCE_TIME, RecordingIngest
    from dvla_data.stages.ingest_images import AHEAD_FRAMES

    recording = bw.synthetic_recording(bw.franka_streams(drop=None), 16.0, seed=5)
    late = int(wrist_logged_late_s * 1e9)
    recording.records = sorted(
        (dataclasses.replace(r, log_ns=r.log_ns + late) if r.topic == CAMERAS["observation.images.wrist_image"] else r for r in recording.records),
        key=lambda r: (r.log_ns, r.topic),
    )
    path = bw.write_mcap_ros2(recording, tmp_path / "late.mcap")
    kept = [f for f in expected_frames(recording, fps=15) if f["kept"]]
    assert len(kept) > 5 * AHEAD_FRAMES
    with open_recording(path) as opened, RecordingIngest(config([path], tmp_path / "out"), opened) as ingest:
        (episode,) = ingest.run().episodes
        stream = episode.frames[next(iter(CAMERAS))].stream
        assert episode.frames[SOURCE_TIME].ravel().tolist() == [f["time"] for f in kept]
        held = []
        for i in range(len(kept)):
            for feature in CAMERAS:
                assert bw.read_code(episode.frames[feature][i]) == kept[i]["chosen"][feature][1] % (1 << bw.BITS), (feature, i)
            held.append(sum(slot is not None for slots in stream.slots.values() for slot in slots))
        with pytest.raises(RuntimeError, match="read once"):
            episode.frames[next(iter(CAMERAS))][0]
    lag_frames = int(wrist_logged_late_s * 15) * 2  # the 30 Hz cameras run ahead while the wrist is late
    assert max(held) <= len(CAMERAS) * (AHEAD_FRAMES + 2) + 2 * lag_frames, max(held)
