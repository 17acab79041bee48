"""The driver side that regenerate (a shard per demo) and ingest (a shard per recording) share.

Each shard writes its own episode dataset and a result record into the stage's staging folder.
A run checks that a resumed staging folder was started with the same settings, keeps the
records an interrupted run finished, runs the other shards on an executor, turns shards that
failed for good into error records, and merges the kept shards, in input order, into the
dataset it publishes whole.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from dvla_data import lerobot_io
from dvla_data.executors import ShardFailure
from dvla_data.progress import ShardProgress

SETTINGS = "config.json"  # in the staging folder: the settings the run was started with


@dataclass
class ShardedOutcome:
    """What a sharded stage's run made: the published dataset (None if nothing was kept), its
    report, and the errors (bad inputs, shards that failed for good)."""

    out: Path | None
    report: dict[str, Any]
    errors: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors and self.out is not None


def changed_settings(found: dict[str, Any], wanted: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two settings mappings."""
    changed = []
    for key in sorted(set(found) | set(wanted)):
        a, b = found.get(key), wanted.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            changed += changed_settings(a, b, f"{prefix}{key}.")
        elif a != b:
            changed.append(f"{prefix}{key}")
    return changed


class ShardedRun:
    """One run of a sharded stage into `out`, through its staging folder.

    Jobs have `index`, `episode_dir`, `result_path` and a `progress` field (a queue, or None)."""

    def __init__(self, stage: str, out: Path, *, overwrite: bool, resume: bool):
        self.stage = stage
        self.resume = resume
        self.output = lerobot_io.StagedOutput.prepare(out, overwrite=overwrite, resume=resume)

    @property
    def staging(self) -> Path:
        return self.output.staging

    def published_report(self) -> dict[str, Any] | None:
        """On --resume of a run that already published: its report (there is nothing to do)."""
        if self.resume and self.output.published and not (self.staging / SETTINGS).exists():
            shutil.rmtree(self.staging, ignore_errors=True)
            return lerobot_io.read_meta_json(self.output.out, f"{self.stage}_report")
        return None

    def check_settings(self, fingerprint: dict[str, Any]) -> None:
        """Record the settings of a new run; refuse to resume one started with others."""
        path = self.staging / SETTINGS
        wanted = json.loads(json.dumps(fingerprint))
        if not path.exists():
            lerobot_io.write_json_atomic(path, wanted)
            return
        changed = changed_settings(json.loads(path.read_text()), wanted)
        if changed:
            raise ValueError(f"cannot resume {self.staging}: it was started with other settings ({', '.join(changed)}); use --overwrite")

    def run_shards(
        self,
        executor: Any,
        process: Callable[[Any], dict[str, Any]],
        jobs: Sequence[Any],
        *,
        finished: Callable[[Any, dict[str, Any]], bool],
        failed: Callable[[Any, ShardFailure], dict[str, Any]],
        names: dict[int, str],
        overall: str,
        progress: Any = None,
    ) -> list[dict[str, Any]]:
        """Every job's result record, in job order. `finished(job, record)` says whether a record
        an earlier run left can stand (else that shard is redone); `failed` makes the error
        record of a shard whose worker died on every attempt (what it left is ignored)."""
        records = {}
        for job in jobs:
            if job.result_path.exists():
                record = json.loads(job.result_path.read_text())
                if finished(job, record):
                    records[job.index] = record
                    continue
            shutil.rmtree(job.episode_dir, ignore_errors=True)
        todo = [job for job in jobs if job.index not in records]
        with ShardProgress(progress, names, len(records), executor, overall=overall) as relay:
            todo = [replace(job, progress=relay.queue) for job in todo]
            for job, record in executor.run(process, todo, poll=relay.drain):
                if isinstance(record, ShardFailure):
                    record = failed(job, record)
                    relay.show((job.index, "done"))
                records[record["index"]] = record
        return [records[job.index] for job in jobs]

    def publish(self, episode_dirs: list[Path], write_metadata: Callable[[Path], None]) -> Path:
        """Merge the kept shards' datasets in the given order, add the stage's metadata, and
        move the result into place."""
        merged = self.staging / "merged"
        with lerobot_io.fresh_dir(merged):
            lerobot_io.merge_datasets(episode_dirs, merged)
            write_metadata(merged)
        self.output.publish(merged)
        return self.output.out

    def discard(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)
