"""regenerate on robosuite's own Lift human demos (recorded with robosuite 1.4.0)."""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from dvla_data import lerobot_io
from dvla_data.sources.demo_files import DemoInputError, open_demo_file
from dvla_data.stages.regenerate import RegenerateConfig, RegenerateStage
from tests.conftest import copy_demos

CLI = [sys.executable, "-m", "dvla_data.cli"]


def test_lift_replays_succeed_with_at_rest_filter(lift_demo_file):
    from dvla_data.sim.envs import make_env
    from dvla_data.sim.replay import PHYSICS, ReplaySettings, replay
    from dvla_data.sources.demo_files import load_demo
    from dvla_data.stages.noop_filter import NoopFilter

    demo_file = open_demo_file(lift_demo_file)
    assert demo_file.layout == "robosuite" and demo_file.demo_keys == ("demo_1", "demo_2", "demo_3")
    env = make_env(demo_file, 64, None)
    settings = ReplaySettings(NoopFilter("at-rest", rest_velocity=1e-3), settle_steps=0)
    for key in demo_file.demo_keys:
        demo = load_demo(demo_file.path, key)
        result = replay(env, demo, settings, PHYSICS)
        assert result.success, key
        assert 80 <= result.noops <= 179, (key, result.noops)
        assert result.fidelity is not None and result.fidelity.max_robot_joint_error_rad < 0.5
    env.close()


def test_lift_with_openvla_filter_fails_every_demo(lift_demo_file, tmp_path):
    outcome = RegenerateStage(RegenerateConfig(raw=lift_demo_file, out=tmp_path / "ds", noop_filter="openvla", workers=2)).run()
    assert outcome.out is None and not (tmp_path / "ds").exists()
    assert outcome.report["totals"] == {"demos": 3, "kept": 0, "failed_replay": 3, "errors": 0, "noops_dropped": 1255, "frames": 0}
    demo_1 = next(d for d in outcome.report["demos"] if d["demo_key"] == "demo_1")
    assert demo_1["noops_dropped"] == 436 and demo_1["raw_steps"] == 482


def test_bad_files_are_reported_and_the_others_go_on(tmp_path, lift_demo_file, lift_one_demo):
    raw = lift_one_demo.parent
    (raw / "truncated.hdf5").write_bytes(lift_demo_file.read_bytes()[:200_000])
    copy_demos(lift_demo_file, raw / "no_actions.hdf5", {"demo_1": "demo_3"}, drop={"demo_1": ["actions"]})
    outcome = RegenerateStage(RegenerateConfig(raw=raw, out=tmp_path / "ds", resolution=64, workers=2)).run()
    assert not outcome.ok
    errors = {(e["source_file"].split("/")[-1], e["demo_key"]): e["error"] for e in outcome.errors}
    assert set(errors) == {("truncated.hdf5", None), ("no_actions.hdf5", "demo_1")}
    assert "not a readable HDF5 file" in errors[("truncated.hdf5", None)]
    assert "actions" in errors[("no_actions.hdf5", "demo_1")]
    dataset = lerobot_io.load_dataset(outcome.out)
    assert dataset.num_episodes == 1 and dataset.num_frames == 213
    assert tuple(dataset[0]["observation.images.image"].shape) == (3, 64, 64)
    assert lerobot_io.read_meta_json(outcome.out, "regenerate_report")["errors"] == outcome.errors


def test_unknown_layout_names_the_file(tmp_path):
    path = tmp_path / "other.hdf5"
    with h5py.File(path, "w") as f:
        f.create_group("data").create_group("demo_0").create_dataset("actions", data=np.zeros((3, 7)))
    with pytest.raises(DemoInputError, match=r"other\.hdf5: unknown layout"):
        open_demo_file(path)


def run_cli(*args, **kwargs):
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, **kwargs)


def test_killed_run_resumes_without_duplicates(tmp_path, lift_demo_file):
    raw = copy_demos(lift_demo_file, tmp_path / "raw" / "lift_two.hdf5", {"demo_1": "demo_3", "demo_2": "demo_3"})
    out = tmp_path / "ds"
    staging = tmp_path / "ds.dvla-partial"
    first_result = staging / "results" / "000000.json"
    proc = subprocess.Popen([*CLI, "regenerate", str(raw), "--out", str(out), "--resolution", "64"], start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while not first_result.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
    assert first_result.exists(), "the first demo never finished"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists()  # nothing half-written is published
    finished_before_kill = json.loads(first_result.read_text())

    refused = run_cli("regenerate", raw, "--out", out, "--resolution", 64)
    assert refused.returncode == 2 and "--resume" in refused.stderr

    resumed = run_cli("regenerate", raw, "--out", out, "--resolution", 64, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert first_result.exists() is False  # staging is gone once published
    dataset = lerobot_io.load_dataset(out)
    episodes = lerobot_io.read_meta_json(out, "episodes")
    assert [e["demo_key"] for e in episodes] == ["demo_1", "demo_2"]
    assert dataset.num_episodes == 2 and dataset.num_frames == 2 * 213
    report = lerobot_io.read_meta_json(out, "regenerate_report")
    assert report["totals"]["kept"] == 2
    assert report["demos"][0] == finished_before_kill  # the finished demo was not redone
