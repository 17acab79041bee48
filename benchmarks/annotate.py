"""Benchmark `annotate` with the openai labeler against a local server with a fixed reply latency.

N segments at concurrency K should take close to N x latency / K seconds (the ideal: the
server's latency is the only cost). Measured in the same run: the stage at concurrency 1 (the
baseline, ideally N x latency) and at concurrency K, on a synthetic dataset of many short
episodes (segments of one episode are labeled in order, so K needs >= K episodes). Prints the
labeling time's ratio to the ideal (target >= 0.8) and the speedup over the baseline; also the
whole stage's time (dataset load, frame decoding, the atomic write of the annotated dataset).

    .venv/bin/python benchmarks/annotate.py [--episodes 48] [--segments-per-episode 2] [--concurrency 8] [--latency 0.2]
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

FPS = 10


def write_dataset(root: Path, episodes: int, frames: int, resolution: int) -> None:
    from dvla_data import lerobot_io

    spec = lerobot_io.DatasetSpec(
        fps=FPS,
        features={
            "observation.images.image": lerobot_io.video_feature(resolution, resolution),
            "action": lerobot_io.vector_feature(["x", "y", "z", "roll", "pitch", "yaw", "gripper"]),
        },
    )
    rng = np.random.default_rng(0)

    def generate():
        for e in range(episodes):
            base = rng.integers(0, 255, (1, resolution, resolution, 3), dtype=np.uint8)
            images = np.repeat(base, frames, axis=0)
            images[:, :, :, 0] = (np.arange(frames)[:, None, None] * 7 + e) % 256
            yield {"observation.images.image": images, "action": np.zeros((frames, 7), np.float32)}, "pick up the ketchup and place it in the basket"

    lerobot_io.write_dataset(root, spec, generate())


def timed_run(dataset: Path, base_url: str, concurrency: int, cache: Path, out: Path) -> dict:
    from dvla_data.stages.annotate import AnnotateConfig, AnnotateStage

    config = AnnotateConfig(
        dataset=dataset,
        labeler="openai",
        base_url=base_url,
        model="fake-vlm",
        segment_seconds=1.0,
        frames_per_segment=4,
        concurrency=concurrency,
        cache_dir=cache,
        out=out,
    )
    started = time.perf_counter()
    outcome = AnnotateStage(config).run()
    seconds = time.perf_counter() - started
    if not outcome.ok:
        raise SystemExit(f"run failed: {outcome.report['failures'][:3]}")
    return {**outcome.report, "stage_seconds": seconds}


@contextlib.contextmanager
def server_process(latency: float) -> Iterator[str]:
    """The fake server in its own process (as a real server is: no shared GIL); its base URL."""
    process = subprocess.Popen([sys.executable, "-m", "tests.fake_vlm_server", "--latency", str(latency)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        yield process.stdout.readline().strip()
    finally:
        process.terminate()
        process.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=48)
    parser.add_argument("--segments-per-episode", type=int, default=2)
    parser.add_argument("--concurrency", type=int, default=8)
    parser.add_argument("--latency", type=float, default=0.2, help="the server's fixed reply latency (s)")
    parser.add_argument("--resolution", type=int, default=128)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        dataset = tmp / "dataset"
        write_dataset(dataset, args.episodes, args.segments_per_episode * FPS, args.resolution)
        with server_process(args.latency) as base_url:
            base = timed_run(dataset, base_url, 1, tmp / "cache-1", tmp / "out-1")
            run = timed_run(dataset, base_url, args.concurrency, tmp / f"cache-{args.concurrency}", tmp / f"out-{args.concurrency}")

    n = run["totals"]["segments"]
    for label, report, k in (("baseline", base, 1), ("stage", run, args.concurrency)):
        ideal = n * args.latency / k
        print(
            f"{label:8s} concurrency {k:2d}: {n} segments labeled in {report['labeling_seconds']:6.2f} s "
            f"(ideal {ideal:5.2f} s, ratio {ideal / report['labeling_seconds']:.2f}); whole stage {report['stage_seconds']:6.2f} s; "
            f"latency mean {report['latency_s']['mean'] * 1000:.0f} ms, p95 {report['latency_s']['p95'] * 1000:.0f} ms"
        )
    ideal = n * args.latency / args.concurrency
    print(f"ratio to the ideal N*{args.latency:g}/K = {ideal:.2f} s: {ideal / run['labeling_seconds']:.2f}  (target >= 0.8)")
    print(f"speedup over concurrency 1: {base['labeling_seconds'] / run['labeling_seconds']:.2f}x  (ideal {args.concurrency}x)")


if __name__ == "__main__":
    main()
