"""regenerate on the shared LIBERO-Object fixture, with the real simulator and lerobot."""

import json

import cv2
import h5py
import numpy as np
import pytest

from dvla_data import lerobot_io
from dvla_data.reports import validate_report
from dvla_data.stages.regenerate import RegenerateConfig, RegenerateStage


def openvla_kept_steps(actions: np.ndarray) -> list[int]:
    """OpenVLA's no-op rule, written out independently of the library."""
    kept, last = [], None
    for t, a in enumerate(actions):
        idle = np.linalg.norm(a[:-1]) < 1e-4 and (last is None or a[-1] == last[-1])
        if not idle:
            kept.append(t)
            last = a
    return kept


@pytest.fixture(scope="module")
def libero_run(libero_regenerated):
    return libero_regenerated


def decoded(dataset, key: str) -> np.ndarray:
    return np.stack([(dataset[i][key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for i in range(len(dataset))])


def test_failing_demos_dropped_and_counts_match(libero_run):
    report = libero_run.report
    assert libero_run.ok, libero_run.errors
    assert report["totals"]["demos"] == 7
    assert report["totals"]["kept"] == 3
    assert report["totals"]["failed_replay"] == 4
    assert report["totals"]["frames"] == 405
    statuses = {(r["source_file"].split("/")[-1][:20], r["demo_key"]): r["status"] for r in report["demos"]}
    assert statuses[("pick_up_the_alphabet", "demo_3")] == "failed_replay"  # drops the can
    assert statuses[("pick_up_the_alphabet", "demo_1")] == "failed_replay"  # fails without its idle steps
    assert statuses[("pick_up_the_cream_ch", "demo_1")] == "failed_replay"
    assert statuses[("pick_up_the_cream_ch", "demo_2")] == "failed_replay"
    validate_report(report, "regenerate_report")
    assert report == lerobot_io.read_meta_json(libero_run.out, "regenerate_report")


def test_dataset_loads_in_lerobot_with_tasks_and_noops_dropped(libero_run):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("local/anything", root=libero_run.out, video_backend="pyav")
    assert dataset.num_episodes == 3 and dataset.num_frames == 405 and dataset.fps == 20
    episodes = lerobot_io.read_meta_json(libero_run.out, "episodes")
    assert [e["episode_index"] for e in episodes] == [0, 1, 2]
    steps = np.asarray(dataset.hf_dataset["source_step"]).reshape(-1)
    episode_index = np.asarray(dataset.hf_dataset["episode_index"])
    for ep in episodes:
        with h5py.File(ep["source_file"]) as f:
            instruction = json.loads(f["data"].attrs["problem_info"])["language_instruction"]
            actions = f["data"][ep["demo_key"]]["actions"][()]
        expected = openvla_kept_steps(actions)
        got = steps[episode_index == ep["episode_index"]].tolist()
        assert got == expected  # one frame per non-no-op action, in order
        assert got[0] > 0  # the idle steps at the start are gone
        assert ep["task"] == instruction
        first = int(np.flatnonzero(episode_index == ep["episode_index"])[0])
        assert dataset[first]["task"] == instruction
        recorded = np.asarray(dataset.hf_dataset["action"])[episode_index == ep["episode_index"]]
        np.testing.assert_allclose(recorded, actions[expected].astype(np.float32))
    state_names = dataset.features["observation.state"]["names"]
    assert len(state_names) == 8 and state_names[0] == "eef_pos_x"


def test_images_are_256_and_upright(libero_run):
    dataset = lerobot_io.load_dataset(libero_run.out)
    episodes = lerobot_io.read_meta_json(libero_run.out, "episodes")
    ep = episodes[0]
    index = 40
    item = dataset[index]
    assert tuple(item["observation.images.image"].shape) == (3, 256, 256)
    assert tuple(item["observation.images.wrist_image"].shape) == (3, 256, 256)
    step = int(item["source_step"])
    with h5py.File(ep["source_file"]) as f:
        raw = f["data"][ep["demo_key"]]["obs"]["agentview_rgb"][step]  # as recorded: OpenGL order, upside down
    ours = cv2.resize((item["observation.images.image"].permute(1, 2, 0).numpy() * 255).astype(np.uint8), (128, 128), interpolation=cv2.INTER_AREA)
    rotated_back = np.abs(ours[::-1, ::-1].astype(int) - raw).mean()
    as_is = np.abs(ours.astype(int) - raw).mean()
    assert rotated_back < 12 < as_is, (rotated_back, as_is)
    meta = lerobot_io.read_meta_json(libero_run.out, "dataset")
    assert "180" in meta["image_convention"]


def test_fidelity_reported_with_versions(libero_run):
    report = libero_run.report
    assert report["versions"]["mujoco"] == "3.3.7" and report["versions"]["robosuite"] == "1.4.0"
    for demo in report["demos"]:
        fid = demo["fidelity"]
        assert fid is not None
        assert 0 <= fid["final_object_pos_error_m"] <= fid["max_object_pos_error_m"]
    kept = [d for d in report["demos"] if d["status"] == "kept"]
    assert all(d["fidelity"]["max_object_pos_error_m"] < 0.05 for d in kept)


def test_existing_output_is_refused(libero_run, libero_raw, libero_assets):
    with pytest.raises(lerobot_io.OutputExistsError, match="--overwrite"):
        RegenerateStage(RegenerateConfig(raw=libero_raw, out=libero_run.out, libero_assets=libero_assets)).run()


def test_workers_and_render_every_step_give_the_same_dataset(libero_run, libero_raw, libero_assets, tmp_path):
    """One worker rendering every step (OpenVLA's way) equals two workers rendering kept steps."""
    out = tmp_path / "baseline"
    baseline = RegenerateStage(
        RegenerateConfig(raw=libero_raw, out=out, libero_assets=libero_assets, workers=1, render_every_step=True)
    ).run()
    assert baseline.ok
    fast, slow = lerobot_io.load_dataset(libero_run.out), lerobot_io.load_dataset(out)
    assert lerobot_io.read_meta_json(libero_run.out, "episodes") == lerobot_io.read_meta_json(out, "episodes")
    for column in ("episode_index", "source_step", "action", "observation.state", "observation.joint_positions"):
        np.testing.assert_array_equal(np.asarray(fast.hf_dataset[column]), np.asarray(slow.hf_dataset[column]))
    for key in ("observation.images.image", "observation.images.wrist_image"):
        np.testing.assert_array_equal(decoded(fast, key), decoded(slow, key))
    renders = {d["demo_key"] + d["source_file"]: d.get("camera_renders") for d in libero_run.report["demos"] if d["status"] == "kept"}
    frames = {d["demo_key"] + d["source_file"]: d["frames"] for d in libero_run.report["demos"] if d["status"] == "kept"}
    assert renders == {k: 2 * v for k, v in frames.items()}  # only kept steps were rendered


def test_missing_assets_is_a_clear_error(libero_raw, tmp_path, monkeypatch):
    from dvla_data.sim.envs import AssetsError

    monkeypatch.delenv("DVLA_LIBERO_ASSETS", raising=False)
    with pytest.raises(AssetsError, match="--libero-assets PATH or set DVLA_LIBERO_ASSETS"):
        RegenerateStage(RegenerateConfig(raw=libero_raw, out=tmp_path / "x")).run()
    with pytest.raises(AssetsError, match="does not exist"):
        RegenerateStage(RegenerateConfig(raw=libero_raw, out=tmp_path / "y", libero_assets=tmp_path / "nope")).run()
    assert list(tmp_path.iterdir()) == []  # nothing was started
