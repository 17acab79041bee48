"""The one module that owns the on-disk dataset format (LeRobot v3.0).

Every stage writes and reads datasets through here, and here only through lerobot's own API
(`LeRobotDataset.create` / `add_frame` / `save_episode` / `finalize`, `aggregate_datasets`), so
that anything in the LeRobot ecosystem reads what we write.

Outputs are published atomically: a stage builds its dataset in a staging folder beside the
output and renames it into place when it is complete, so an output folder is either absent or a
whole dataset. Project metadata (reports, provenance) lives under `meta/dvla/`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

DVLA_META_DIR = Path("meta") / "dvla"
VIDEO_BACKEND = "pyav"  # torchcodec needs system FFmpeg libraries; pyav ships its own.


def _quiet_lerobot() -> None:
    # lerobot warns at import that torchcodec cannot load (we choose pyav explicitly), draws
    # tqdm bars inside our own progress display, and lets FFmpeg log every mp4 remux.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    os.environ.setdefault("TQDM_DISABLE", "1")
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only
    import av.logging

    av.logging.set_level(av.logging.ERROR)


def repo_id_for(root: Path) -> str:
    """A local repo id: lerobot wants one, but never touches the Hub when `root` is given."""
    return f"local/{Path(root).name.replace('.', '_') or 'dataset'}"


def video_feature(height: int, width: int) -> dict[str, Any]:
    return {"dtype": "video", "shape": (height, width, 3), "names": ["height", "width", "channel"]}


def vector_feature(names: list[str], dtype: str = "float32") -> dict[str, Any]:
    return {"dtype": dtype, "shape": (len(names),), "names": list(names)}


def scalar_feature(dtype: str = "int64") -> dict[str, Any]:
    return {"dtype": dtype, "shape": (1,), "names": None}


@dataclass(frozen=True)
class DatasetSpec:
    """What every episode of a dataset has: fps, features, robot type."""

    fps: int
    features: dict[str, dict[str, Any]]
    robot_type: str | None = None

    def check_episode(self, frames: Mapping[str, np.ndarray]) -> int:
        """Validate an episode's arrays against the features; returns its length."""
        missing = set(self.features) - set(frames)
        if missing:
            raise ValueError(f"episode is missing features {sorted(missing)}")
        lengths = {key: len(frames[key]) for key in self.features}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"episode features have different lengths: {lengths}")
        length = next(iter(lengths.values()))
        if length == 0:
            raise ValueError("episode has no frames")
        for key, feature in self.features.items():
            shape = tuple(np.asarray(frames[key]).shape[1:])
            if shape != tuple(feature["shape"]):
                raise ValueError(f"feature {key!r} has per-frame shape {shape}, expected {tuple(feature['shape'])}")
        return length


def write_dataset(root: Path, spec: DatasetSpec, episodes: Iterator[tuple[Mapping[str, np.ndarray], str]]) -> int:
    """Write episodes (arrays of frames, task string) into a new dataset at `root`.

    `finalize` runs whatever happens, so a failure part way leaves readable parquet files
    (callers still discard the folder: only whole datasets are published). Returns the episode count.
    """
    _quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset.create(
        repo_id=repo_id_for(root),
        fps=spec.fps,
        features=spec.features,
        root=root,
        robot_type=spec.robot_type,
        use_videos=True,
        video_backend=VIDEO_BACKEND,
        # Encode frames as they arrive instead of writing a PNG per frame first.
        streaming_encoding=True,
    )
    count = 0
    try:
        for frames, task in episodes:
            length = spec.check_episode(frames)
            for i in range(length):
                frame = {key: _frame_value(frames[key][i], spec.features[key]) for key in spec.features}
                frame["task"] = task
                dataset.add_frame(frame)
            dataset.save_episode()
            count += 1
    finally:
        dataset.finalize()
    return count


def _frame_value(value: Any, feature: Mapping[str, Any]) -> Any:
    if feature["dtype"] in ("video", "image"):
        return np.ascontiguousarray(value, dtype=np.uint8)
    return np.asarray(value, dtype=feature["dtype"]).reshape(feature["shape"])


def merge_datasets(sources: list[Path], out_root: Path) -> None:
    """Concatenate datasets, in the given order, into a new dataset (lerobot's aggregation)."""
    _quiet_lerobot()
    from lerobot.datasets.aggregate import aggregate_datasets

    if not sources:
        raise ValueError("nothing to merge: no source datasets")
    aggregate_datasets(
        repo_ids=[repo_id_for(s) for s in sources],
        roots=[Path(s) for s in sources],
        aggr_repo_id=repo_id_for(out_root),
        aggr_root=Path(out_root),
    )


def load_dataset(root: Path, **kwargs: Any):
    """Open a dataset for reading with lerobot's `LeRobotDataset`."""
    _quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(repo_id_for(root), root=Path(root), video_backend=VIDEO_BACKEND, **kwargs)


def read_info(root: Path) -> dict[str, Any]:
    """The dataset's `meta/info.json` (fps, features, counts)."""
    return json.loads((Path(root) / "meta" / "info.json").read_text())


def read_columns(root: Path, columns: list[str]) -> dict[str, np.ndarray]:
    """Non-video columns of every frame, read straight from the parquet files (no decoding,
    no per-frame `__getitem__`), in dataset order. `episode_index`, `frame_index` and `index`
    always come along. Vector features come back as 2-D arrays [frames, dim]."""
    import pyarrow.parquet as pq

    root = Path(root)
    features = read_info(root)["features"]
    unknown = [c for c in columns if c not in features or features[c]["dtype"] == "video"]
    if unknown:
        readable = sorted(k for k, f in features.items() if f["dtype"] != "video")
        raise KeyError(f"{root}: no column {', '.join(map(repr, unknown))}; the dataset has {', '.join(readable)}")
    wanted = list(dict.fromkeys(["index", "episode_index", "frame_index", *columns]))
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no parquet files under data/")
    table = pq.ParquetDataset(files).read(columns=wanted).sort_by("index")
    out: dict[str, np.ndarray] = {}
    for name in wanted:
        column = table.column(name)
        if features[name]["dtype"] == "string":
            out[name] = np.asarray(column.to_pylist(), dtype=object)
            continue
        values = column.to_numpy(zero_copy_only=False)
        if values.dtype == object:  # fixed-size list column: one array per frame
            values = np.stack(values)
        out[name] = values
    return out


def is_dataset(root: Path) -> bool:
    return (Path(root) / "meta" / "info.json").is_file()


def write_meta_json(root: Path, name: str, payload: Any) -> Path:
    """Write `meta/dvla/<name>.json` atomically."""
    path = Path(root) / DVLA_META_DIR / f"{name}.json"
    write_json_atomic(path, payload)
    return path


def read_meta_json(root: Path, name: str) -> Any:
    return json.loads((Path(root) / DVLA_META_DIR / f"{name}.json").read_text())


def write_json_atomic(path: Path, payload: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=False, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


class OutputExistsError(FileExistsError):
    pass


@dataclass
class StagedOutput:
    """An output dataset folder built in a staging folder beside it and published whole.

    `staging/` keeps the work of an unfinished run (e.g. one finished episode dataset per demo);
    `--resume` continues from it, `--overwrite` discards it and any published output.
    """

    out: Path
    staging: Path

    @classmethod
    def prepare(cls, out: Path, *, overwrite: bool = False, resume: bool = False) -> "StagedOutput":
        out = Path(out).absolute()
        staging = out.with_name(out.name + ".dvla-partial")
        if overwrite and resume:
            raise ValueError("--overwrite and --resume exclude each other")
        if overwrite:
            shutil.rmtree(out, ignore_errors=True)
            shutil.rmtree(staging, ignore_errors=True)
        elif not resume:
            if out.exists():
                raise OutputExistsError(f"{out} already exists: pass --overwrite to replace it or --resume to continue it")
            if staging.exists():
                raise OutputExistsError(
                    f"{staging} holds an unfinished run for {out}: pass --resume to continue it or --overwrite to start over"
                )
        staging.mkdir(parents=True, exist_ok=True)
        return cls(out=out, staging=staging)

    @property
    def published(self) -> bool:
        return is_dataset(self.out)

    def publish(self, built: Path) -> None:
        """Move a complete dataset folder into place and drop the staging folder."""
        if self.out.exists():
            shutil.rmtree(self.out)
        os.replace(built, self.out)
        shutil.rmtree(self.staging, ignore_errors=True)


@contextlib.contextmanager
def fresh_dir(path: Path) -> Iterator[Path]:
    """A folder that is removed again if the block fails."""
    shutil.rmtree(path, ignore_errors=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        yield path
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)
        raise
