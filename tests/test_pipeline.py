"""`dvla-data run`: pipeline configs, fingerprints, executors (local processes and a real Ray)."""

from __future__ import annotations

import functools
import os
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from dvla_data import lerobot_io
from dvla_data.cli import app
from dvla_data.executors import LocalExecutor, RayExecutor, ShardFailure
from dvla_data.pipeline import PipelineConfigError, PipelineRunner, load_pipeline, pipeline_from_mapping
from dvla_data.stages.regenerate import RegenerateConfig, RegenerateStage

from .conftest import copy_demos


# -- config validation ----------------------------------------------------------------------------
def test_config_errors_name_the_offending_key(tmp_path):
    bad = {"name": "x", "stages": [{"regenerate": {"raw": "a"}}, {"subgoals": {"chunk": "five", "chunkk": 3}}]}
    with pytest.raises(PipelineConfigError) as err:
        pipeline_from_mapping(bad, base=tmp_path)
    assert "stages[1].subgoals.chunk: 'five' is not of type 'integer'" in str(err.value)
    assert "'chunkk' was unexpected" in str(err.value)
    with pytest.raises(PipelineConfigError, match=r"stages\[0\].*regenerate or ingest"):
        pipeline_from_mapping({"name": "x", "stages": [{"subgoals": {"chunk": 5}}]}, base=tmp_path)
    with pytest.raises(PipelineConfigError, match=r"stages\[0\]"):
        pipeline_from_mapping({"name": "x", "stages": [{"resample": {}}]}, base=tmp_path)


def test_shipped_pipelines_are_valid():
    repo = Path(__file__).resolve().parents[1]
    kinds = {}
    for name in ("libero", "robosuite_lift", "franka"):
        pipeline = load_pipeline(repo / "pipelines" / f"{name}.yaml")
        kinds[name] = [s.kind for s in pipeline.stages]
    assert kinds["libero"] == ["regenerate", "subgoals", "annotate", "fit-fast"]
    assert kinds["franka"] == ["ingest", "subgoals", "annotate", "fit-fast"]
    assert load_pipeline(repo / "pipelines" / "libero.yaml").stage("subgoals").settings["chunk"] == 5
    assert load_pipeline(repo / "pipelines" / "franka.yaml").stage("subgoals").settings["chunk"] == 50


def test_cli_bad_config_is_a_usage_error(tmp_path):
    config = tmp_path / "p.yaml"
    config.write_text(yaml.safe_dump({"name": "x", "stages": [{"regenerate": {"raw": "a", "resolutoin": 128}}]}))
    result = CliRunner().invoke(app, ["run", str(config)])
    assert result.exit_code == 2
    assert "stages[0].regenerate" in result.output and "resolutoin" in result.output


# -- fingerprints ---------------------------------------------------------------------------------
def _write_pipeline(path: Path, raw: Path, segment_seconds: float) -> Path:
    config = {
        "name": "lift_one",
        "out": "out",
        "stages": [
            {"regenerate": {"raw": str(raw)}},
            {"subgoals": {"chunk": 5}},
            {"annotate": {"labeler": "heuristic", "segment_seconds": segment_seconds}},
            {"fit-fast": {"horizon": 5, "vocab_size": 512, "holdout": 0.0}},
        ],
    }
    path.write_text(yaml.safe_dump(config))
    return path


def test_rerun_skips_unchanged_stages_and_redoes_downstream_of_a_change(tmp_path, lift_demo_file):
    raw = copy_demos(lift_demo_file, tmp_path / "raw" / "lift_one.hdf5", {"demo_1": "demo_3"})
    config = _write_pipeline(tmp_path / "lift.yaml", raw, 3.0)

    first = PipelineRunner(load_pipeline(config)).run()
    assert first.ok and first.ran == ["regenerate", "subgoals", "annotate", "fit-fast"]
    final = lerobot_io.load_dataset(tmp_path / "out" / "02-annotate")
    assert {"subgoal_index", "reasoning", "observation.images.image"} <= set(final.features)

    again = PipelineRunner(load_pipeline(config)).run()
    assert again.ok and again.ran == [] and again.skipped == ["regenerate", "subgoals", "annotate", "fit-fast"]

    _write_pipeline(config, raw, 2.0)  # annotate settings changed
    changed = PipelineRunner(load_pipeline(config)).run()
    assert changed.ok and changed.skipped == ["regenerate", "subgoals"] and changed.ran == ["annotate", "fit-fast"]
    assert lerobot_io.read_meta_json(tmp_path / "out" / "02-annotate", "annotate_report")["settings"]["segment_seconds"] == 2.0

    forced = PipelineRunner(load_pipeline(config)).run(start_from="subgoals")
    assert forced.ran == ["subgoals", "annotate", "fit-fast"] and forced.skipped == ["regenerate"]


# -- executors ------------------------------------------------------------------------------------
def _die_once(marker_dir: Path, value: int) -> int:
    marker = Path(marker_dir) / f"{value}.attempted"
    if value % 2 == 0 and not marker.exists():
        marker.touch()
        os._exit(1)  # the worker process dies mid-job
    return value * 10


def test_local_executor_retries_jobs_of_a_dead_worker(tmp_path):
    results = dict(LocalExecutor(workers=2).run(functools.partial(_die_once, tmp_path), range(5)))
    assert results == {i: i * 10 for i in range(5)}
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    results = dict(LocalExecutor(workers=1, max_retries=0).run(functools.partial(_die_once, fresh), [0]))
    assert isinstance(results[0], ShardFailure) and results[0].attempts == 1


def test_missing_ray_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(RuntimeError, match=r"pip install 'dvla-data\[ray\]'"):
        list(RayExecutor().run(abs, [1]))


def _kill_during_first_attempt(fn, marker: Path, victim: int, job):
    """Runs `fn(job)`, but the first attempt at job `victim` has its worker killed 2 s in."""
    if job.index == victim and not Path(marker).exists():
        Path(marker).touch()
        threading.Timer(2.0, os._exit, (1,)).start()
    return fn(job)


class _KillingRayExecutor(RayExecutor):
    def __init__(self, marker: Path, victim: int, **kwargs):
        super().__init__(**kwargs)
        self.marker, self.victim = marker, victim

    def run(self, fn, jobs, poll=None):
        return super().run(functools.partial(_kill_during_first_attempt, fn, self.marker, self.victim), jobs, poll)


def _decoded(dataset, key: str) -> np.ndarray:
    return np.stack([(dataset[i][key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for i in range(len(dataset))])


def test_ray_with_a_killed_shard_equals_the_local_executor(tmp_path, libero_raw, libero_assets, libero_regenerated):
    ray = pytest.importorskip("ray")
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the killer runs in Ray workers
    local = libero_regenerated
    victim = next(d["index"] for d in local.report["demos"] if d["status"] == "kept")
    marker = tmp_path / "killed-once"
    out = tmp_path / "ray"
    try:
        outcome = RegenerateStage(RegenerateConfig(raw=libero_raw, out=out, libero_assets=libero_assets)).run(
            executor=_KillingRayExecutor(marker, victim, workers=2)
        )
    finally:
        ray.shutdown()
    assert marker.exists(), "the fault was not injected"
    assert outcome.ok, outcome.errors
    assert outcome.report["totals"] == local.report["totals"]
    assert lerobot_io.read_meta_json(out, "episodes") == lerobot_io.read_meta_json(local.out, "episodes")
    ours, theirs = lerobot_io.load_dataset(out), lerobot_io.load_dataset(local.out)
    for column in ("episode_index", "source_step", "action", "observation.state"):
        np.testing.assert_array_equal(np.asarray(ours.hf_dataset[column]), np.asarray(theirs.hf_dataset[column]))
    for key in ("observation.images.image", "observation.images.wrist_image"):
        np.testing.assert_array_equal(_decoded(ours, key), _decoded(theirs, key))
