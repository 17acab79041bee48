"""Benchmark how `regenerate` scales with workers, on the local executor and on Ray, in one run.

Prints frames per second for 1 and 2 workers on each executor, the scaling ratio from 1 to 2
workers (target >= 1.8x on 2 cores) and Ray's overhead against the local executor.

    .venv/bin/python benchmarks/scale.py [--raw DIR] [--libero-assets DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "libero"


def timed(raw: Path, assets: Path, out: Path, executor) -> tuple[float, int]:
    from dvla_data.stages.regenerate import RegenerateConfig, RegenerateStage

    started = time.perf_counter()
    outcome = RegenerateStage(RegenerateConfig(raw=raw, out=out, libero_assets=assets)).run(executor=executor)
    if not outcome.ok:
        raise SystemExit(f"run failed: {outcome.errors}")
    return time.perf_counter() - started, outcome.report["totals"]["frames"]


def main() -> None:
    from dvla_data.executors import LocalExecutor, RayExecutor

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--raw", type=Path, default=SHARED / "raw" / "libero_object")
    parser.add_argument("--libero-assets", type=Path, default=SHARED / "assets")
    args = parser.parse_args()

    import ray

    seconds: dict[tuple[str, int], float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("local", "ray"):
            for workers in (1, 2):
                # The Ray executor starts a local Ray with `workers` CPUs (Ray's start-up is counted).
                executor = LocalExecutor(workers) if name == "local" else RayExecutor(workers=workers)
                try:
                    s, frames = timed(args.raw, args.libero_assets, Path(tmp) / f"{name}{workers}", executor)
                finally:
                    if name == "ray":
                        ray.shutdown()
                seconds[name, workers] = s
                print(f"{name:5s} {workers} worker(s): {s:7.1f} s  {frames / s:5.2f} frames/s", flush=True)
    for name in ("local", "ray"):
        print(f"{name}: scaling 1 -> 2 workers {seconds[name, 1] / seconds[name, 2]:.2f}x (target >= 1.8x on 2 cores)")
    for workers in (1, 2):
        print(f"ray overhead vs local, {workers} worker(s): {seconds['ray', workers] / seconds['local', workers] - 1:+.1%}")


if __name__ == "__main__":
    main()
