"""Benchmark `ingest` against the LeRobot writer alone, measured in the same run.

Input:    a 60-second Franka recording written with the real bag writers (tests/bag_writers.py):
          ZED left raw bgra8 and ZED right JPEG at 30 Hz, RealSense wrist rgb8 at 15 Hz,
          joint states at 100 Hz, gripper at 10 Hz; pipelines/franka_ingest.yaml (15 fps, 256x256).
Baseline: `lerobot_io.write_dataset` on the very frames the ingest writes (decoded, synced,
          resized images already in memory): the floor no ingest can beat.
Ingest:   the per-recording work (read and synchronise, then decode and resize while the
          writer encodes), and the whole stage (also finding the files, merging the episode,
          publishing), one worker.
Runs alternate and the best of each counts; CPU seconds (all threads) are printed beside the
wall-clock seconds, as a shared machine can slow either side.
Target:   ingest throughput >= 0.8 x the writer's (reading and syncing are not the bottleneck).

    .venv/bin/python benchmarks/ingest.py [--seconds 60] [--container ros1_bag] [--zed 376x672] [--wrist 480x640] [--repeats 2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # for tests.bag_writers


def scene_frames(height: int, width: int, count: int, seed: int) -> list[np.ndarray]:
    """Camera-like pictures: a smooth textured scene seen by a slowly panning camera."""
    import cv2

    rng = np.random.default_rng(seed)
    scene = cv2.GaussianBlur(rng.integers(0, 255, (height * 2, width * 2, 3), dtype=np.uint8), (0, 0), 6)
    scene = cv2.normalize(scene, None, 0, 255, cv2.NORM_MINMAX)
    frames = []
    for k in range(count):
        dy, dx = int(height / 2 * (1 + np.sin(k / 40))), int(width / 2 * (1 + np.cos(k / 55)))
        frame = scene[dy : dy + height, dx : dx + width].copy()
        cv2.circle(frame, (int(width * (0.3 + 0.4 * (k % 90) / 90)), height // 2), height // 8, (200, 60, 40), -1)
        frames.append(frame)
    return frames


def write_recording(folder: Path, seconds: float, container: str, zed: tuple[int, int], wrist: tuple[int, int]) -> Path:
    from tests import bag_writers as bw

    cycle = 90  # distinct pictures per camera, reused in turn
    left, right, hand = (scene_frames(*size, cycle, seed) for size, seed in ((zed, 0), (zed, 1), (wrist, 2)))
    left_msgs = [bw.RawImage.from_rgb(f, "bgra8") for f in left]
    right_msgs = [bw.Compressed.from_rgb(f) for f in right]
    hand_msgs = [bw.RawImage.from_rgb(f, "rgb8") for f in hand]
    streams = [
        bw.StreamSpec("/zed_left/image_raw", 30, 0.05, lambda k: left_msgs[k % cycle]),
        bw.StreamSpec("/zed_right/image_raw/compressed", 30, 0.06, lambda k: right_msgs[k % cycle]),
        bw.StreamSpec("/wrist/color/image_raw", 15, 0.11, lambda k: hand_msgs[k % cycle]),
        bw.StreamSpec("/franka/joint_states", 100, 0.0, lambda k: bw.Joints(tuple(bw.PUBLISHED_JOINT_ORDER), tuple(bw.joint_positions(k)[n] for n in bw.PUBLISHED_JOINT_ORDER))),
        bw.StreamSpec("/franka/gripper/joint_states", 10, 0.02, lambda k: bw.Joints(tuple(bw.FINGERS), tuple(bw.joint_positions(k)[n] for n in bw.FINGERS))),
    ]
    recording = bw.synthetic_recording(streams, seconds, task="put the cup on the rack")
    folder.mkdir(parents=True)
    return bw.CONTAINERS[container](recording, folder)


def main() -> None:
    from dvla_data import lerobot_io
    from dvla_data.sources.bags import open_recording
    from dvla_data.stages.ingest import SOURCE_TIME, IngestConfig, IngestStage, RecordingIngest, dataset_spec

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--container", default="ros1_bag", choices=["ros1_bag", "rosbag2_sqlite3", "rosbag2_mcap", "mcap_ros2", "mcap_ros1"])
    parser.add_argument("--zed", default="376x672", help="ZED image height x width")
    parser.add_argument("--wrist", default="480x640", help="wrist camera image height x width")
    parser.add_argument("--repeats", type=int, default=2, help="alternating runs of ingest and writer; the best of each counts")
    args = parser.parse_args()
    size = lambda text: tuple(int(v) for v in text.split("x"))  # noqa: E731
    mapping = yaml.safe_load((REPO / "pipelines" / "franka_ingest.yaml").read_text())

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        started = time.perf_counter()
        bag = write_recording(tmp / "bags", args.seconds, args.container, size(args.zed), size(args.wrist))
        megabytes = sum(p.stat().st_size for p in ([bag] if bag.is_file() else bag.rglob("*")) if p.is_file()) / 1e6
        print(f"input: {args.seconds:.0f} s {args.container} recording, {megabytes:.0f} MB (written in {time.perf_counter() - started:.0f} s)")

        config = IngestConfig.from_mapping(mapping, paths=[bag], out=tmp / "stage")
        # Alternated, the best of each kept (the machine may be shared): reading, syncing and
        # decoding everything into memory, the writer alone on those frames, the per-recording
        # work (images decoded while the writer encodes), the whole stage (in a process that has
        # imported lerobot already, like the writer's runs).
        runs: dict[str, list[tuple[float, float]]] = {"sync": [], "recording": [], "writer": [], "stage": []}
        for repeat in range(args.repeats):
            clock = Clock()
            with open_recording(bag) as recording, RecordingIngest(config, recording) as ingest:
                result = ingest.run()
                episodes = [({k: v if isinstance(v, np.ndarray) else list(v) for k, v in e.frames.items()}, e.task) for e in result.episodes]
            runs["sync"].append(clock.read())
            spec = dataset_spec(config, result.action_names)
            frames = sum(len(e.frames[SOURCE_TIME]) for e in result.episodes)
            clock = Clock()
            lerobot_io.write_dataset(tmp / f"writer_only{repeat}", spec, iter(episodes))
            runs["writer"].append(clock.read())
            del episodes, result
            clock = Clock()
            with open_recording(bag) as recording, RecordingIngest(config, recording) as ingest:
                result = ingest.run()
                lerobot_io.write_dataset(tmp / f"recording{repeat}", spec, ((e.frames, e.task) for e in result.episodes))
            runs["recording"].append(clock.read())
            clock = Clock()
            outcome = IngestStage(IngestConfig.from_mapping(mapping, paths=[bag], out=tmp / f"stage{repeat}")).run()
            runs["stage"].append(clock.read())
            if not outcome.ok or outcome.report["totals"]["frames"] != frames:
                raise SystemExit(f"ingest failed: {outcome.errors}")

    best = {name: min(times) for name, times in runs.items()}
    writer_s = best["writer"][0]
    streams = outcome.report["files"][0]["streams"]
    print(f"frames written: {frames} at {config.fps} fps, 3 cameras at {config.resolution[0]}x{config.resolution[1]}; "
          f"max skew {max(s['skew_ms']['max'] for s in streams):.1f} ms")
    rows = [("LeRobot writer alone", "writer"), ("ingest: read + sync + decode", "sync"),
            ("ingest: per-recording work", "recording"), ("ingest stage (find .. publish)", "stage")]
    for label, name in rows:
        wall, cpu = best[name]
        ratio = f"  ratio {writer_s / wall:.2f} (target >= 0.8)" if name in ("recording", "stage") else ""
        print(f"{label:32s} {wall:6.1f} s  {frames / wall:6.1f} frames/s  ({cpu:5.1f} CPU s){ratio}")
    # Frames per CPU second: what the ratio is where neither side waits for a busy machine.
    print(f"per CPU second: stage / writer alone = {best['writer'][1] / best['stage'][1]:.2f}; "
          f"read + sync + decode take {best['sync'][1] / best['writer'][1]:.0%} of the writer's CPU time")


class Clock:
    """Wall and CPU (all threads of this process) seconds since it was made."""

    def __init__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def read(self) -> tuple[float, float]:
        return time.perf_counter() - self.wall, time.process_time() - self.cpu

if __name__ == "__main__":
    main()
