"""Benchmark how `regenerate` scales with workers, on the local executor and on Ray, in one run.

Prints frames per second for 1 and 2 workers on each executor, the scaling ratio from 1 to 2
workers (target >= 1.8x on 2 cores), the ceiling the cores allow (a single worker is already
more than one thread) and Ray's overhead against the local executor. The input is
the raw folder's files copied `--copies` times (default 3: 21 demos of the shared fixture), so
that start-up and the final merge weigh as little as they do on real collections.

    .venv/bin/python benchmarks/scale.py [--raw DIR] [--libero-assets DIR] [--copies 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TQDM_DISABLE", "1")  # Ray imports tqdm before lerobot would quiet it
REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "libero"


def timed(raw: Path, assets: Path, out: Path, executor) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds of this process and its child processes (local workers; Ray's
    workers are not our children), frames written."""
    from dvla_data.stages.regenerate import RegenerateConfig, RegenerateStage

    cpu = lambda: sum(os.times()[:4])  # noqa: E731 - user + system, self and children
    started, cpu_started = time.perf_counter(), cpu()
    outcome = RegenerateStage(RegenerateConfig(raw=raw, out=out, libero_assets=assets)).run(executor=executor)
    if not outcome.ok:
        raise SystemExit(f"run failed: {outcome.errors}")
    return time.perf_counter() - started, cpu() - cpu_started, outcome.report["totals"]["frames"]


def main() -> None:
    from dvla_data.executors import LocalExecutor, RayExecutor

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--raw", type=Path, default=SHARED / "raw" / "libero_object")
    parser.add_argument("--libero-assets", type=Path, default=SHARED / "assets")
    parser.add_argument("--copies", type=int, default=3, help="copies of each raw file in the input")
    args = parser.parse_args()

    import ray

    seconds: dict[tuple[str, int], float] = {}
    cores_busy: dict[int, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw"
        raw.mkdir()
        for copy in range(args.copies):
            for path in sorted(args.raw.glob("*.hdf5")):
                shutil.copy(path, raw / f"{path.stem}_copy{copy}{path.suffix}")
        print(f"input: {args.copies} copies of {args.raw}", flush=True)
        for name in ("local", "ray"):
            for workers in (1, 2):
                # The Ray executor starts a local Ray with `workers` CPUs (Ray's start-up is counted).
                executor = LocalExecutor(workers) if name == "local" else RayExecutor(workers=workers)
                try:
                    s, cpu_s, frames = timed(raw, args.libero_assets, Path(tmp) / f"{name}{workers}", executor)
                finally:
                    if name == "ray":
                        ray.shutdown()
                seconds[name, workers] = s
                if name == "local":
                    cores_busy[workers] = cpu_s / s
                # A single worker is already more than one thread (renderer, video encoder), so
                # the cores it keeps busy bound what a second worker can add on 2 cores.
                cores = f"  {cpu_s / s:.2f} cores busy" if name == "local" else ""
                print(f"{name:5s} {workers} worker(s): {s:7.1f} s  {frames / s:5.2f} frames/s{cores}", flush=True)
    # Two workers can at best keep all cores busy: with one worker keeping c cores busy, the
    # scaling on n cores is at most min(2, n / c).
    ceiling = min(2.0, (os.cpu_count() or 1) / cores_busy[1])
    print(f"ceiling on {os.cpu_count()} cores: min(2, {os.cpu_count()} / {cores_busy[1]:.2f} cores busy with 1 worker) = {ceiling:.2f}x")
    for name in ("local", "ray"):
        scaling = seconds[name, 1] / seconds[name, 2]
        print(f"{name}: scaling 1 -> 2 workers {scaling:.2f}x (target >= 1.8x on 2 cores; {scaling / ceiling:.0%} of the ceiling)")
    for workers in (1, 2):
        print(f"ray overhead vs local, {workers} worker(s): {seconds['ray', workers] / seconds['local', workers] - 1:+.1%}")


if __name__ == "__main__":
    main()
