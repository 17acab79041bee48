"""Benchmark `regenerate` against OpenVLA's way of doing it, measured in the same run.

Baseline: one process, every step rendered (OpenVLA's regenerate_libero_dataset.py).
Stage:    a physics-only replay that captures the state behind each kept observation, then
          only successful demos' kept steps rendered from those states, `--workers` processes.
Also: the stage's rendered frames per second against a render-only measurement of the same
number of frames (the floor no replay strategy can beat).

    .venv/bin/python benchmarks/regenerate.py [--raw DIR] [--workers 2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "libero"


def timed_run(config) -> tuple[float, dict]:
    from dvla_data.stages.regenerate import RegenerateStage

    started = time.perf_counter()
    outcome = RegenerateStage(config).run()
    if not outcome.ok:
        raise SystemExit(f"run failed: {outcome.errors}")
    return time.perf_counter() - started, outcome.report


def render_only_seconds(raw: Path, assets: Path, frames: int, resolution: int) -> float:
    """Seconds to render `frames` frames of both cameras in a LIBERO scene, with no physics."""
    from dvla_data.sim.envs import CAMERAS, make_env
    from dvla_data.sources.demo_files import find_demo_files, load_demo, open_demo_file

    demo_file = open_demo_file(find_demo_files(raw)[0])
    env = make_env(demo_file, resolution, assets)
    demo = load_demo(demo_file.path, demo_file.demo_keys[0])
    env.reset_to(demo.states[0], demo.model_file)
    sim = env._inner.sim
    started = time.perf_counter()
    for _ in range(frames):
        for cam in CAMERAS:
            sim.render(camera_name=cam, width=resolution, height=resolution)
    seconds = time.perf_counter() - started
    env.close()
    return seconds


def main() -> None:
    from dvla_data.stages.regenerate import RegenerateConfig

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--raw", type=Path, default=SHARED / "raw" / "libero_object")
    parser.add_argument("--libero-assets", type=Path, default=SHARED / "assets")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--resolution", type=int, default=256)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        common = dict(raw=args.raw, libero_assets=args.libero_assets, resolution=args.resolution)
        base_s, base_report = timed_run(RegenerateConfig(out=Path(tmp) / "baseline", workers=1, render_every_step=True, **common))
        stage_s, report = timed_run(RegenerateConfig(out=Path(tmp) / "stage", workers=args.workers, **common))
    if base_report["totals"] != report["totals"]:
        raise SystemExit(f"baseline and stage disagree: {base_report['totals']} vs {report['totals']}")
    frames = report["totals"]["frames"]
    floor_s = render_only_seconds(args.raw, args.libero_assets, frames, args.resolution)
    print(f"input: {args.raw} ({report['totals']['demos']} demos, {frames} frames kept)")
    print(f"baseline (1 process, render every step): {base_s:7.1f} s")
    print(f"stage    ({args.workers} workers, render kept steps): {stage_s:7.1f} s")
    print(f"speedup: {base_s / stage_s:.2f}x  (target >= 2x on 2 cores)")
    print(f"stage throughput: {frames / stage_s:.1f} frames/s; render-only floor: {frames / floor_s:.1f} frames/s "
          f"(one process) -> stage at {floor_s / stage_s:.0%} of the single-process render floor")


if __name__ == "__main__":
    main()
