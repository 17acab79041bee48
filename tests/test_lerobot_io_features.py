"""`lerobot_io.add_frame_features`: per-frame features, lerobot language columns, atomic updates."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dvla_data import lerobot_io

INT = {"dtype": "int64", "shape": (1,), "names": None}
STRING = {"dtype": "string", "shape": (1,), "names": None}


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def leftovers(root: Path) -> list[str]:
    return sorted(p.name for p in root.parent.iterdir() if p.name.startswith(root.name + ".dvla-"))


@pytest.fixture
def dataset(tmp_path, libero_dataset) -> Path:
    return Path(shutil.copytree(libero_dataset, tmp_path / "libero"))


@pytest.fixture
def frames(libero_dataset) -> dict[str, np.ndarray]:
    return lerobot_io.read_columns(libero_dataset, [])


def subtask(text: str, timestamp: float) -> dict:
    return {"role": "assistant", "content": text, "style": "subtask", "timestamp": timestamp, "camera": None, "tool_calls": None}


def test_adds_numbers_vectors_strings_and_language_that_lerobot_loads(tmp_path, dataset, frames):
    n = len(frames["index"])
    before = tree_digest(dataset)
    vectors = np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32)
    language = {
        0: [subtask("place it in the basket", 2.5), subtask("pick up the alphabet soup", 0.0)],
        2: [subtask("pick up the cream cheese", 0.0)],
    }
    out = lerobot_io.add_frame_features(
        dataset,
        {
            "progress": (frames["frame_index"] * 2, INT),
            "probe": (vectors, {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]}),
            "reasoning": ([f"frame {i}" for i in range(n)], STRING),
        },
        out=tmp_path / "out",
        language_persistent=language,
        meta_files={"notes.json": '{"made_by": "test"}', "raw/blob.bin": b"\x00\x01"},
    )
    assert out == tmp_path / "out"
    assert tree_digest(dataset) == before  # the source is untouched
    assert leftovers(out) == []

    loaded = lerobot_io.load_dataset(out)
    assert loaded.meta.features["reasoning"]["dtype"] == "string"
    assert loaded.meta.features["language_persistent"]["dtype"] == "language"
    assert loaded.meta.has_language_columns
    for i in (0, 137, n - 1):
        item = loaded[i]
        assert int(item["progress"]) == 2 * frames["frame_index"][i]
        assert np.allclose(item["probe"].numpy(), vectors[i])
        assert item["reasoning"] == f"frame {i}"
        episode = int(item["episode_index"])
        # every frame of an episode carries the episode's rows, sorted by time; others get none
        expected = sorted(language.get(episode, []), key=lambda r: r["timestamp"])
        assert item["language_persistent"] == expected
    # plain parquet readers see the same values
    columns = lerobot_io.read_columns(out, ["progress", "reasoning"])
    assert np.array_equal(columns["progress"], frames["frame_index"] * 2)
    assert columns["reasoning"][5] == "frame 5"

    # videos are copied byte for byte, the project's metadata comes along, and so do the new files
    after = tree_digest(out)
    videos = [k for k in before if k.startswith("videos/")]
    assert videos and all(after[k] == before[k] for k in videos)
    assert after["meta/dvla/episodes.json"] == before["meta/dvla/episodes.json"]
    assert lerobot_io.read_meta_json(out, "notes") == {"made_by": "test"}
    assert (out / "meta/dvla/raw/blob.bin").read_bytes() == b"\x00\x01"
    assert json.loads((out / "meta/stats.json").read_text())["action"] == json.loads((dataset / "meta/stats.json").read_text())["action"]

    # lerobot's own aggregation still takes the dataset
    merged = tmp_path / "merged"
    lerobot_io.merge_datasets([out, out], merged)
    twice = lerobot_io.load_dataset(merged)
    assert twice.num_frames == 2 * n and twice[n + 3]["reasoning"] == "frame 3"


def test_in_place_replaces_features_and_keeps_the_others(dataset, frames):
    n = len(frames["index"])
    rows = {1: [subtask("first", 0.0)]}
    lerobot_io.add_frame_features(dataset, {"score": (np.zeros(n), {"dtype": "float32", "shape": (1,)})}, language_persistent=rows)
    lerobot_io.add_frame_features(dataset, {"reasoning": (["r"] * n, STRING)})
    assert lerobot_io.load_dataset(dataset)[200]["language_persistent"] == rows[1]  # survived a later rewrite

    # a second pass replaces score (with another dtype too) and the language rows
    returned = lerobot_io.add_frame_features(
        dataset, {"score": (np.arange(n), INT)}, language_persistent={1: [subtask("second", 1.0)]}
    )
    assert returned == dataset and leftovers(dataset) == []
    info = lerobot_io.read_info(dataset)
    assert info["features"]["score"]["dtype"] == "int64"
    assert list(info["features"]).count("score") == 1
    item = lerobot_io.load_dataset(dataset)[200]
    assert int(item["score"]) == 200 and item["reasoning"] == "r"
    assert [r["content"] for r in item["language_persistent"]] == ["second"]


def test_a_failure_mid_way_leaves_the_dataset_as_it_was(tmp_path, dataset, frames, monkeypatch):
    import lerobot.datasets.dataset_tools as dataset_tools

    n = len(frames["index"])
    lerobot_io.add_frame_features(dataset, {"score": (np.zeros(n, dtype=np.int64), INT)})
    before = tree_digest(dataset)

    def crash(*args, **kwargs):
        raise RuntimeError("disk full")

    # after the parquet files are rewritten, while the videos are copied
    monkeypatch.setattr(dataset_tools, "_copy_videos", crash)
    with pytest.raises(RuntimeError, match="disk full"):
        lerobot_io.add_frame_features(dataset, {"score": (np.ones(n, dtype=np.int64), INT)})
    with pytest.raises(RuntimeError, match="disk full"):
        lerobot_io.add_frame_features(dataset, {"other": (np.ones(n, dtype=np.int64), INT)}, out=tmp_path / "out")
    assert tree_digest(dataset) == before
    assert leftovers(dataset) == [] and not (tmp_path / "out").exists()
    assert int(lerobot_io.load_dataset(dataset)[7]["score"]) == 0


def test_swap_without_atomic_exchange_and_repair_after_a_cut(dataset, frames, monkeypatch):
    n = len(frames["index"])
    # a filesystem without renameat2(RENAME_EXCHANGE): two renames
    monkeypatch.setattr(lerobot_io, "_exchange_folders", lambda a, b: False)
    lerobot_io.add_frame_features(dataset, {"score": (np.full(n, 3), INT)})
    assert int(lerobot_io.load_dataset(dataset)[0]["score"]) == 3 and leftovers(dataset) == []

    # a run cut off between those two renames left only the old dataset, moved aside
    previous = dataset.with_name(dataset.name + ".dvla-previous")
    dataset.rename(previous)
    lerobot_io.add_frame_features(dataset, {"score": (np.full(n, 4), INT)})
    assert int(lerobot_io.load_dataset(dataset)[0]["score"]) == 4 and leftovers(dataset) == []


def test_a_second_writer_is_turned_away(dataset, frames):
    import fcntl

    score = {"score": (np.zeros(len(frames["index"]), dtype=np.int64), INT)}
    before = tree_digest(dataset)
    with open(dataset.with_name(dataset.name + ".dvla-lock"), "a") as other_run:
        fcntl.flock(other_run, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(lerobot_io.OutputBusyError, match="is being written by another run"):
            lerobot_io.add_frame_features(dataset, score)
    assert tree_digest(dataset) == before
    lerobot_io.add_frame_features(dataset, score)  # free again
    assert leftovers(dataset) == []


@pytest.mark.parametrize(
    "features, language, message",
    [
        ({"score": (np.zeros(10), INT)}, None, "10 values for a dataset of 405 frames"),
        ({"score": (np.zeros((405, 2)), INT)}, None, r"per-frame shape \(2,\), the feature says \(1,\)"),
        ({"score": (np.zeros(405), INT)}, None, "float64 values cannot be stored as int64"),
        ({"frame_index": (np.zeros(405, dtype=np.int64), INT)}, None, "column lerobot maintains"),
        ({"observation.images.image": (np.zeros(405, dtype=np.int64), INT)}, None, "cameras cannot be replaced"),
        ({"reasoning": ([1] * 405, STRING)}, None, "the value at index 0 is int, not str"),
        ({"score": (np.zeros(405), {"dtype": "video", "shape": (1,)})}, None, "not a number type or 'string'"),
        ({}, {7: [subtask("x", 0.0)]}, r"episodes \[7\], which the dataset does not have"),
        ({}, {0: [{**subtask("x", 0.0), "style": "vqa"}]}, "belongs in language_events"),
        ({}, {0: [subtask("x", 999.0)]}, "episode 0: .*'timestamp' must be seconds within the episode"),
        ({}, {0: [{**subtask("x", 0.0), "mood": "happy"}]}, r"unknown fields \['mood'\]"),
        ({}, None, "no features to add"),
    ],
)
def test_bad_input_is_refused_before_anything_is_written(dataset, features, language, message):
    before = tree_digest(dataset)
    with pytest.raises(ValueError, match=message):
        lerobot_io.add_frame_features(dataset, features, language_persistent=language)
    assert tree_digest(dataset) == before and leftovers(dataset) == []


def test_refuses_an_existing_output_and_odd_meta_names(tmp_path, dataset, frames):
    score = {"score": (np.zeros(len(frames["index"]), dtype=np.int64), INT)}
    (tmp_path / "taken").mkdir()
    with pytest.raises(lerobot_io.OutputExistsError, match="taken already exists"):
        lerobot_io.add_frame_features(dataset, score, out=tmp_path / "taken")
    with pytest.raises(ValueError, match="must be a relative path inside meta/dvla/"):
        lerobot_io.add_frame_features(dataset, score, meta_files={"../info.json": "{}"})
    with pytest.raises(FileNotFoundError, match="not a LeRobot dataset"):
        lerobot_io.add_frame_features(tmp_path / "taken", score)
    with pytest.raises(ValueError, match="lies inside the dataset"):
        lerobot_io.add_frame_features(dataset, score, out=dataset / "meta" / "copy")
    lerobot_io.add_frame_features(dataset, score, out=tmp_path / "taken", overwrite=True)
    assert lerobot_io.is_dataset(tmp_path / "taken") and leftovers(tmp_path / "taken") == []
