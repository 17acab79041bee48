"""Subgoal frames: offsets, the episode-end clamp, reproducibility, the torch dataset, the CLI."""

import collections
import hashlib
import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from dvla_data import lerobot_io
from dvla_data.datasets import SubgoalFrameDataset
from dvla_data.reports import validate_report
from dvla_data.stages.subgoals import INDEX_IDENTITY, SOURCE_IDENTITY, SubgoalConfig, SubgoalStage, offset_range

CAMERA, WRIST = "observation.images.image", "observation.images.wrist_image"
LONG_DEMOS = [("apple", 400), ("pear", 250)]


def write_synthetic(root: Path, demos: list[tuple[str, int]]) -> Path:
    """A dataset written through lerobot_io, one episode per (name, length), with the source
    record regenerate writes (meta/dvla/episodes.json)."""
    spec = lerobot_io.DatasetSpec(
        fps=20, features={CAMERA: lerobot_io.video_feature(64, 64), "action": lerobot_io.vector_feature(["x", "y"])}
    )

    def episodes():
        for name, length in demos:
            frames = np.arange(length)
            image = np.broadcast_to((frames * 7 % 256).astype(np.uint8)[:, None, None, None], (length, 64, 64, 3))
            yield {CAMERA: image, "action": np.stack([frames, -frames], 1).astype(np.float32)}, f"pick the {name}"

    lerobot_io.write_dataset(root, spec, episodes())
    records = [
        {"episode_index": i, "source_file": f"/raw/{name}_demo.hdf5", "demo_key": "demo_0", "task": f"pick the {name}"}
        for i, (name, _) in enumerate(demos)
    ]
    lerobot_io.write_meta_json(root, "episodes", records)
    return root


@pytest.fixture(scope="module")
def long_dataset(tmp_path_factory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("long") / "forward", LONG_DEMOS)


@pytest.fixture(scope="module")
def reversed_dataset(tmp_path_factory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("long") / "reversed", LONG_DEMOS[::-1])


@pytest.fixture(scope="module")
def libero_subgoals(tmp_path_factory, libero_dataset):
    """The LIBERO fixture with subgoals for C = 5, updated in place."""
    root = Path(shutil.copytree(libero_dataset, tmp_path_factory.mktemp("subgoals") / "libero"))
    return SubgoalStage(SubgoalConfig(dataset=root, chunk=5)).run()


def subgoal_columns(root: Path) -> dict[str, np.ndarray]:
    return lerobot_io.read_columns(root, ["subgoal_index", "subgoal_offset"])


def per_episode(columns: dict[str, np.ndarray]):
    for episode in np.unique(columns["episode_index"]):
        rows = columns["episode_index"] == episode
        yield int(episode), columns["frame_index"][rows], columns["subgoal_index"][rows], columns["subgoal_offset"][rows]


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def leftovers(root: Path) -> list[str]:
    return sorted(p.name for p in root.parent.iterdir() if p.name.startswith(root.name + ".dvla-"))


def test_offset_range():
    assert offset_range(1) == (1, 1)
    assert offset_range(5) == (5, 5)
    assert offset_range(7) == (7, 7)
    assert offset_range(10) == (9, 11)  # 0.9 * 10 is 9.000000000000002 in floating point
    assert offset_range(20) == (18, 22)
    assert offset_range(50) == (45, 55)
    with pytest.raises(ValueError, match="at least 1"):
        offset_range(0)


def test_chunk_5_gives_k_5_and_clamps_at_the_episode_end(libero_subgoals, libero_dataset):
    root = libero_subgoals.out
    assert root.name == "libero" and leftovers(root) == []  # updated in place
    columns = subgoal_columns(root)
    for _, frames, subgoal, offset in per_episode(columns):
        last = frames.max()
        assert np.array_equal(subgoal, np.minimum(frames + 5, last))
        assert np.array_equal(offset, subgoal - frames)
        assert set(offset[frames + 5 <= last]) == {5}
        assert offset[np.argsort(frames)][-6:].tolist() == [5, 4, 3, 2, 1, 0]

    meta = lerobot_io.read_meta_json(root, "subgoals")
    validate_report(meta, "subgoals_report")
    assert (meta["chunk"], meta["seed"], meta["camera"], meta["offset_range"]) == (5, 0, CAMERA, [5, 5])
    assert meta["episode_identity"] == SOURCE_IDENTITY
    assert meta["clamped_frames"] == 3 * 5 and meta["frames"] == 405
    info = lerobot_io.read_info(root)
    assert info["features"]["subgoal_index"]["dtype"] == info["features"]["subgoal_offset"]["dtype"] == "int64"
    # lerobot itself reads the new features; the dataset's own metadata survived
    loaded = lerobot_io.load_dataset(root)
    assert int(loaded[42]["subgoal_index"]) == columns["subgoal_index"][42]
    assert lerobot_io.read_meta_json(root, "episodes") == lerobot_io.read_meta_json(libero_dataset, "episodes")


def decode_directly(root: Path, camera: str, episode: int, frame: int) -> torch.Tensor:
    """Frame `frame` of `episode`, decoded with PyAV alone, as a [3, H, W] float tensor in [0, 1]."""
    info = lerobot_io.read_info(root)
    files = sorted((root / "meta/episodes").glob("*/*.parquet"))
    row = next(r for r in pq.ParquetDataset(files).read().to_pylist() if r["episode_index"] == episode)
    start = row[f"videos/{camera}/from_timestamp"]
    chunk, file = row[f"videos/{camera}/chunk_index"], row[f"videos/{camera}/file_index"]
    path = root / info["video_path"].format(video_key=camera, chunk_index=chunk, file_index=file)
    with av.open(str(path)) as container:
        for number, picture in enumerate(container.decode(video=0)):
            if number == round(start * info["fps"]) + frame:
                return torch.from_numpy(picture.to_ndarray(format="rgb24")).permute(2, 0, 1).float() / 255
    raise AssertionError(f"{path} has no frame {frame} of episode {episode}")


def test_subgoal_image_is_the_frame_at_subgoal_index(libero_subgoals):
    root = libero_subgoals.out
    dataset = SubgoalFrameDataset(root)
    columns = subgoal_columns(root)
    assert len(dataset) == 405 and dataset.camera == CAMERA
    last_frames = np.flatnonzero(np.diff(columns["episode_index"], append=-1))
    for i in [0, 77, *(int(last_frames[0]) + d for d in (-2, 0, 1)), 404]:
        item = dataset[i]
        episode, frame, subgoal = int(item["episode_index"]), int(item["frame_index"]), int(item["subgoal_index"])
        assert subgoal == columns["subgoal_index"][i]
        assert torch.equal(item["subgoal_image"], decode_directly(root, CAMERA, episode, subgoal))
        assert torch.equal(item[CAMERA], decode_directly(root, CAMERA, episode, frame))
        assert torch.equal(item["subgoal_image"], item[CAMERA]) == (subgoal == frame)

    wrist = SubgoalFrameDataset(root, camera=WRIST)[77]
    assert torch.equal(wrist["subgoal_image"], decode_directly(root, WRIST, 0, int(wrist["subgoal_index"])))
    batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=4)))
    assert batch["subgoal_image"].shape == (4, 3, 256, 256) and batch["subgoal_index"].tolist() == [5, 6, 7, 8]


def test_subgoal_dataset_needs_subgoals_and_a_video_camera(libero_dataset, libero_subgoals):
    with pytest.raises(ValueError, match="no subgoal_index feature; run `dvla-data subgoals`"):
        SubgoalFrameDataset(libero_dataset)
    with pytest.raises(ValueError, match="no video camera 'action'"):
        SubgoalFrameDataset(libero_subgoals.out, camera="action")


def test_chunk_50_offsets_span_45_to_55(tmp_path, long_dataset):
    outcome = SubgoalStage(SubgoalConfig(dataset=long_dataset, chunk=50, out=tmp_path / "out")).run()
    assert outcome.out == tmp_path / "out" and outcome.report["offset_range"] == [45, 55]
    assert not lerobot_io.read_info(long_dataset)["features"].get("subgoal_index")  # the source is untouched
    drawn = collections.Counter()
    for _, frames, subgoal, offset in per_episode(subgoal_columns(outcome.out)):
        last = frames.max()
        free = frames + 55 <= last  # frames no draw can push past the end
        drawn.update(offset[free].tolist())
        assert np.all(subgoal[frames >= last - 45] == last)  # every draw passes the end here
        assert np.all((subgoal >= frames) & (subgoal <= last))
        assert np.all((offset >= 45) | (subgoal == last))
    assert sorted(drawn) == list(range(45, 56))
    assert min(drawn.values()) > 20  # 540 draws over 11 values: about 49 each if uniform


def test_same_seed_same_offsets_whatever_the_episode_order(tmp_path, long_dataset, reversed_dataset):
    def offsets(dataset, seed, name):
        out = SubgoalStage(SubgoalConfig(dataset=dataset, chunk=50, seed=seed, out=tmp_path / name)).run().out
        tasks = {e["episode_index"]: e["task"] for e in lerobot_io.read_meta_json(out, "episodes")}
        return {tasks[episode]: offset[np.argsort(frames)] for episode, frames, _, offset in per_episode(subgoal_columns(out))}

    first, again, other_seed = offsets(long_dataset, 0, "a"), offsets(long_dataset, 0, "b"), offsets(long_dataset, 1, "c")
    reordered = offsets(reversed_dataset, 0, "d")
    assert list(first) == ["pick the apple", "pick the pear"] and list(reordered) == ["pick the pear", "pick the apple"]
    for task in first:
        assert np.array_equal(first[task], again[task])
        assert np.array_equal(first[task], reordered[task])
        assert not np.array_equal(first[task], other_seed[task])
    assert lerobot_io.read_meta_json(tmp_path / "d", "subgoals")["episode_identity"] == SOURCE_IDENTITY

    # without the source record the episode index is the identity, and the metadata says so
    bare = Path(shutil.copytree(long_dataset, tmp_path / "bare"))
    (bare / lerobot_io.DVLA_META_DIR / "episodes.json").unlink()
    assert SubgoalStage(SubgoalConfig(dataset=bare, chunk=50)).run().report["episode_identity"] == INDEX_IDENTITY


def test_rerun_in_place_with_another_seed_replaces_the_features(tmp_path, long_dataset):
    root = Path(shutil.copytree(long_dataset, tmp_path / "ds"))
    SubgoalStage(SubgoalConfig(dataset=root, chunk=10, seed=0)).run()
    first = subgoal_columns(root)["subgoal_offset"]
    SubgoalStage(SubgoalConfig(dataset=root, chunk=10, seed=1, camera=CAMERA)).run()
    second = subgoal_columns(root)["subgoal_offset"]
    assert not np.array_equal(first, second) and set(second) <= set(range(0, 12))
    assert lerobot_io.read_meta_json(root, "subgoals")["seed"] == 1
    assert list(lerobot_io.read_info(root)["features"]).count("subgoal_offset") == 1
    assert int(lerobot_io.load_dataset(root)[3]["subgoal_offset"]) == second[3]
    assert leftovers(root) == []


def test_a_killed_run_leaves_the_dataset_whole(tmp_path, long_dataset):
    root = Path(shutil.copytree(long_dataset, tmp_path / "ds"))
    before = tree_digest(root)
    # killed while lerobot copies the videos, after the new parquet files are written
    script = (
        "import os, signal, sys\n"
        "import lerobot.datasets.dataset_tools as tools\n"
        "tools._copy_videos = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)\n"
        "from dvla_data.stages.subgoals import SubgoalConfig, SubgoalStage\n"
        "SubgoalStage(SubgoalConfig(dataset=sys.argv[1], chunk=5)).run()\n"
    )
    killed = subprocess.run([sys.executable, "-c", script, str(root)], capture_output=True, text=True)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert tree_digest(root) == before
    assert leftovers(root) == ["ds.dvla-build", "ds.dvla-lock"]  # the unfinished copy; the lock died with its holder
    SubgoalStage(SubgoalConfig(dataset=root, chunk=5)).run()
    assert leftovers(root) == [] and "subgoal_index" in lerobot_io.read_info(root)["features"]


def dvla_data(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dvla_data.cli", *map(str, args)], capture_output=True, text=True)


def test_cli_exit_codes(tmp_path, long_dataset):
    root = Path(shutil.copytree(long_dataset, tmp_path / "ds"))
    done = dvla_data("subgoals", root, "--chunk", 5, "--seed", 3)
    assert done.returncode == 0, done.stderr
    assert "650 frames in 2 episodes; k in 5..5 (chunk 5, seed 3)" in done.stderr and str(root) in done.stderr
    assert json.loads((root / "meta/dvla/subgoals.json").read_text())["seed"] == 3

    copy = tmp_path / "copy"
    assert dvla_data("subgoals", root, "--chunk", 50, "--out", copy).returncode == 0
    taken = dvla_data("subgoals", root, "--chunk", 50, "--out", copy)
    assert taken.returncode == 2 and "already exists" in taken.stderr

    camera = dvla_data("subgoals", root, "--chunk", 5, "--camera", "observation.images.top")
    assert camera.returncode == 2 and f"no camera 'observation.images.top'; the dataset has {CAMERA}" in camera.stderr
    missing = dvla_data("subgoals", tmp_path / "nothing", "--chunk", 5)
    assert missing.returncode == 2 and "not a LeRobot dataset" in missing.stderr
    assert dvla_data("subgoals", root, "--chunk", 0).returncode == 2
    assert dvla_data("subgoals", root).returncode == 2  # --chunk is required


@pytest.mark.slow
def test_chunk_50_on_regenerated_robosuite_lift(tmp_path, lift_demo_file):
    from dvla_data.stages.regenerate import RegenerateConfig, RegenerateStage

    lift = RegenerateStage(RegenerateConfig(raw=lift_demo_file, out=tmp_path / "lift", workers=2)).run()
    assert lift.ok
    SubgoalStage(SubgoalConfig(dataset=lift.out, chunk=50, seed=7)).run()
    drawn = collections.Counter()
    for _, frames, subgoal, offset in per_episode(subgoal_columns(lift.out)):
        last = frames.max()
        drawn.update(offset[frames + 55 <= last].tolist())
        assert np.all((subgoal <= last) & ((offset >= 45) | (subgoal == last)))
    assert sorted(drawn) == list(range(45, 56))
    item = SubgoalFrameDataset(lift.out)[100]
    assert torch.equal(item["subgoal_image"], decode_directly(lift.out, CAMERA, 0, int(item["subgoal_index"])))
