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
    # lerobot hands logging back to FFmpeg's own callback while merging; quiet that one too.
    av.logging.set_libav_level(av.logging.ERROR)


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

    def check_episode(self, frames: Mapping[str, Any]) -> int:
        """Check an episode has every feature, all of one length; returns the length. Values
        are arrays, or any sequences of per-frame values (read once, in order: they may be
        streamed); each frame's shape is checked as it is written."""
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
            values = frames[key]
            if isinstance(values, np.ndarray) and tuple(values.shape[1:]) != tuple(feature["shape"]):
                raise ValueError(f"feature {key!r} has per-frame shape {tuple(values.shape[1:])}, expected {tuple(feature['shape'])}")
        return length


def write_dataset(root: Path, spec: DatasetSpec, episodes: Iterator[tuple[Mapping[str, Any], str]]) -> int:
    """Write episodes (arrays of frames, task string; see `DatasetSpec.check_episode`) into a
    new dataset at `root`.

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
        # Encode frames as they arrive instead of writing a PNG per frame first. lerobot's
        # streaming encoder is made for live capture and drops frames when its queue is full
        # (a busy machine); an unbounded queue (0) makes it wait for the encoder instead.
        streaming_encoding=True,
        encoder_queue_maxsize=0,
    )
    count = 0
    try:
        for frames, task in episodes:
            length = spec.check_episode(frames)
            for i in range(length):
                frame = {key: _frame_value(frames[key][i], key, i, spec.features[key]) for key in spec.features}
                frame["task"] = task
                dataset.add_frame(frame)
            dataset.save_episode()
            count += 1
    finally:
        dataset.finalize()
    check_video_frames(root)
    return count


def check_video_frames(root: Path) -> None:
    """Every camera's videos hold exactly one frame per dataset frame (a dropped or missing
    frame would shift every later timestamp)."""
    import av

    info = read_info(root)
    for key, feature in info["features"].items():
        if feature["dtype"] != "video":
            continue
        frames = 0
        for path in sorted((Path(root) / "videos" / key).glob("chunk-*/file-*.mp4")):
            with av.open(str(path)) as container:
                frames += container.streams.video[0].frames
        if frames != info["total_frames"]:
            raise RuntimeError(f"{root}: videos of {key} hold {frames} frames, the dataset has {info['total_frames']}")


def _frame_value(value: Any, key: str, index: int, feature: Mapping[str, Any]) -> Any:
    if feature["dtype"] in ("video", "image"):
        image = np.ascontiguousarray(value, dtype=np.uint8)
        if image.shape != tuple(feature["shape"]):
            raise ValueError(f"feature {key!r} frame {index} has shape {image.shape}, expected {tuple(feature['shape'])}")
        return image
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
    check_video_frames(out_root)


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


def require_dataset(root: Path) -> Path:
    """`root` as an absolute path; FileNotFoundError naming it if it is not a dataset."""
    root = Path(root).absolute()
    if not is_dataset(root):
        raise FileNotFoundError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    return root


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


# Columns lerobot itself maintains in every dataset: never replaced by `add_frame_features`.
CORE_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
_BUILD_SUFFIX = ".dvla-build"  # the new dataset, built beside its destination
_SCRATCH_SUFFIX = ".dvla-scratch"  # the intermediate copy when features are replaced
_PREVIOUS_SUFFIX = ".dvla-previous"  # the old dataset during a two-rename swap
_LOCK_SUFFIX = ".dvla-lock"  # held by the run writing the dataset


def add_frame_features(
    root: Path,
    features: Mapping[str, tuple[np.ndarray, Mapping[str, Any]]],
    *,
    out: Path | None = None,
    language_persistent: Mapping[int, list[dict[str, Any]]] | None = None,
    meta_files: Mapping[str, str | bytes] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write dataset `root` with per-frame features added; returns the written dataset's path.

    `features` maps a name to (values in dataset order, i.e. by `index`, shaped [frames, *shape];
    its feature info: dtype an int/float/bool numpy dtype or "string", shape, names). A feature
    that exists already is replaced (except lerobot's core columns and the cameras).
    `language_persistent` maps an episode index to its rows (the struct of
    `lerobot.datasets.language`: role, content, style, timestamp, camera, tool_calls); as in
    lerobot's own annotation writer every frame of an episode carries the episode's whole list,
    and episodes left out get an empty one. `meta_files` are written under `meta/dvla/` (names
    relative to it). Files of `root` outside lerobot's own (such as `meta/dvla/`) are carried over.

    The copy is made by lerobot's `modify_features` (parquet rewritten, videos copied, never
    re-encoded) in a folder beside the destination, then moved into place. With `out=None` (or
    `out == root`) the two folders are exchanged in one `renameat2(RENAME_EXCHANGE)`, so `root` is
    at every moment the whole old dataset or the whole new one; where the filesystem cannot
    exchange, two renames are used and the next call repairs an interruption between them.
    Replacing a feature costs one more copy: `modify_features` cannot remove and add a name in one pass.
    A lock beside each dataset written (`<name>.dvla-lock`) turns a second concurrent writer away
    with `OutputBusyError`. Bad input raises ValueError before anything is written.
    """
    _quiet_lerobot()
    from lerobot.datasets.dataset_tools import modify_features
    from lerobot.datasets.language import LANGUAGE_PERSISTENT, language_feature_info

    root = Path(root).absolute()
    target = root if out is None or Path(out).absolute() == root else Path(out).absolute()
    if not root.parent.is_dir():
        raise FileNotFoundError(f"{root}: not a LeRobot dataset (no such folder)")
    if root in target.parents:
        raise ValueError(f"the output {target} lies inside the dataset {root}")
    target.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as locks:
        for path in sorted({root, target}):
            locks.enter_context(_update_lock(path))
            _recover_interrupted_swap(path)
        if not is_dataset(root):
            raise FileNotFoundError(f"{root}: not a LeRobot dataset (no meta/info.json)")
        if target != root and target.exists() and not overwrite:
            raise OutputExistsError(f"{target} already exists: choose another output or allow overwriting it")
        meta_paths = {name: _meta_file_path(name) for name in meta_files or {}}

        info = read_info(root)
        row_index, row_episode = _parquet_rows(root)
        additions: dict[str, tuple[np.ndarray, dict[str, Any]]] = {}
        for name, (values, feature) in features.items():
            feature = _checked_feature(root, name, feature, info["features"])
            # lerobot's copy takes the values in parquet row order, not by `index`.
            additions[name] = (_checked_values(root, name, values, feature, len(row_index))[row_index], feature)
        if language_persistent is not None:
            column = _language_persistent_column(root, language_persistent, row_episode, info["fps"])
            additions[LANGUAGE_PERSISTENT] = (column, language_feature_info()[LANGUAGE_PERSISTENT])
        if not additions:
            raise ValueError(f"{root}: no features to add")

        build = target.with_name(target.name + _BUILD_SUFFIX)
        scratch = target.with_name(target.name + _SCRATCH_SUFFIX)
        for leftover in (build, scratch):  # from a run that was killed
            shutil.rmtree(leftover, ignore_errors=True)
        try:
            source = load_dataset(root)
            replaced = [name for name in additions if name in source.meta.features]
            if replaced:
                modify_features(source, remove_features=replaced, output_dir=scratch, repo_id=repo_id_for(scratch))
                source = load_dataset(scratch)
            modify_features(source, add_features=additions, output_dir=build, repo_id=repo_id_for(target))
            _carry_extra_files(root, build)
            for name, content in (meta_files or {}).items():
                path = build / DVLA_META_DIR / meta_paths[name]
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(content.encode() if isinstance(content, str) else content)
            _move_into_place(build, target)
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
            shutil.rmtree(build, ignore_errors=True)
    return target


class OutputBusyError(OutputExistsError):
    """Another run is writing the same dataset."""


@contextlib.contextmanager
def _update_lock(dataset: Path) -> Iterator[None]:
    """One writer per dataset folder: a second run fails at once instead of clearing away the
    first one's work in progress (or losing its update)."""
    import fcntl

    path = dataset.with_name(dataset.name + _LOCK_SUFFIX)
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputBusyError(f"{dataset} is being written by another run (it holds {path})") from None
        try:
            yield
        finally:
            path.unlink(missing_ok=True)


def _meta_file_path(name: str) -> Path:
    path = Path(name)
    if path.is_absolute() or ".." in path.parts or not path.parts:
        raise ValueError(f"meta file name {name!r} must be a relative path inside meta/dvla/")
    return path


def _parquet_rows(root: Path) -> tuple[np.ndarray, np.ndarray]:
    """`index` and `episode_index` of every parquet row, in the order lerobot's `modify_features`
    visits them (data files sorted by path, rows in file order)."""
    import pyarrow.parquet as pq

    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no parquet files under data/")
    tables = [pq.read_table(path, columns=["index", "episode_index"]) for path in files]
    index = np.concatenate([t.column("index").to_numpy() for t in tables])
    episode = np.concatenate([t.column("episode_index").to_numpy() for t in tables])
    if not np.array_equal(np.sort(index), np.arange(len(index))):
        raise ValueError(f"{root}: the `index` column is not 0..{len(index) - 1}, one row per frame")
    return index, episode


def _checked_feature(root: Path, name: str, feature: Mapping[str, Any], existing: Mapping[str, Any]) -> dict[str, Any]:
    from lerobot.datasets.language import LANGUAGE_COLUMNS

    where = f"{root}: feature {name!r}"
    if name in CORE_FEATURES or name in LANGUAGE_COLUMNS:
        raise ValueError(f"{where} is a column lerobot maintains itself; it cannot be set here")
    if name in existing and existing[name]["dtype"] in ("video", "image"):
        raise ValueError(f"{where} is a camera; cameras cannot be replaced")
    if not {"dtype", "shape"} <= set(feature):
        raise ValueError(f"{where}: its feature info needs 'dtype' and 'shape', got {sorted(feature)}")
    dtype, shape = feature["dtype"], tuple(feature["shape"])
    if dtype == "string":
        if shape != (1,):
            raise ValueError(f"{where}: string features hold one string per frame (shape (1,)), not {shape}")
    else:
        try:
            kind = np.dtype(dtype).kind
        except TypeError:
            kind = None
        if kind not in ("b", "i", "u", "f"):
            raise ValueError(f"{where}: dtype {dtype!r} is not a number type or 'string'")
    return {"dtype": dtype, "shape": shape, "names": feature.get("names")}


def _checked_values(root: Path, name: str, values: Any, feature: Mapping[str, Any], frames: int) -> np.ndarray:
    where = f"{root}: feature {name!r}"
    if len(values) != frames:
        raise ValueError(f"{where}: {len(values)} values for a dataset of {frames} frames")
    if feature["dtype"] == "string":
        array = np.empty(len(values), dtype=object)
        array[:] = list(values)
        wrong = next((i for i, v in enumerate(array) if not isinstance(v, str)), None)
        if wrong is not None:
            raise ValueError(f"{where}: the value at index {wrong} is {type(array[wrong]).__name__}, not str")
    else:
        array = np.asarray(values)
        scalar = feature["shape"] == (1,)
        if array.shape[1:] != feature["shape"] and not (scalar and array.ndim == 1):
            raise ValueError(f"{where}: values have per-frame shape {array.shape[1:]}, the feature says {feature['shape']}")
        try:
            array = array.astype(feature["dtype"], casting="same_kind")
        except TypeError:
            raise ValueError(f"{where}: {array.dtype} values cannot be stored as {feature['dtype']}") from None
        if scalar:
            array = array.reshape(len(array))
    return array


def _language_persistent_column(
    root: Path, rows_by_episode: Mapping[int, list[dict[str, Any]]], row_episode: np.ndarray, fps: int
) -> np.ndarray:
    episodes, lengths = np.unique(row_episode, return_counts=True)
    durations = dict(zip(episodes.tolist(), (lengths / fps).tolist()))
    unknown = sorted(set(map(int, rows_by_episode)) - set(durations))
    if unknown:
        raise ValueError(f"{root}: language_persistent rows for episodes {unknown}, which the dataset does not have")
    rows = {
        int(episode): sorted(
            (_language_persistent_row(root, int(episode), row, durations[int(episode)]) for row in episode_rows),
            key=lambda r: (r["timestamp"], r["style"], r["role"]),  # lerobot's writer order
        )
        for episode, episode_rows in rows_by_episode.items()
    }
    column = np.empty(len(row_episode), dtype=object)
    for i, episode in enumerate(row_episode.tolist()):
        column[i] = rows.get(episode, [])
    return column


def _language_persistent_row(root: Path, episode: int, row: Mapping[str, Any], duration: float) -> dict[str, Any]:
    from lerobot.datasets.language import LANGUAGE_PERSISTENT, PERSISTENT_ROW_FIELDS, column_for_style, validate_camera_field

    where = f"{root}: episode {episode}: language_persistent row {dict(row)!r}"
    unknown = sorted(set(row) - set(PERSISTENT_ROW_FIELDS))
    if unknown:
        raise ValueError(f"{where} has unknown fields {unknown} (allowed: {', '.join(PERSISTENT_ROW_FIELDS)})")
    role, content, style = row.get("role"), row.get("content"), row.get("style")
    camera, tool_calls, timestamp = row.get("camera"), row.get("tool_calls"), row.get("timestamp")
    if not isinstance(role, str):
        raise ValueError(f"{where}: 'role' must be a string")
    try:
        if column_for_style(style) != LANGUAGE_PERSISTENT:
            raise ValueError(f"style {style!r} belongs in language_events")
        validate_camera_field(style, camera)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    if isinstance(timestamp, bool) or not isinstance(timestamp, (int, float, np.number)) or not 0 <= timestamp <= duration:
        raise ValueError(f"{where}: 'timestamp' must be seconds within the episode (0 to {duration:.3f})")
    if content is not None and not isinstance(content, str):
        raise ValueError(f"{where}: 'content' must be a string or None")
    if tool_calls is not None and not isinstance(tool_calls, list):
        raise ValueError(f"{where}: 'tool_calls' must be a list or None")
    if content is None and not tool_calls:
        raise ValueError(f"{where}: a row needs 'content' or 'tool_calls'")
    return {"role": role, "content": content, "style": style, "timestamp": float(timestamp), "camera": camera, "tool_calls": tool_calls}


def _carry_extra_files(source: Path, built: Path) -> None:
    """Copy the files lerobot's copy does not make (meta/dvla/, READMEs): everything outside
    data/, videos/ and meta/episodes/ that the new dataset lacks."""
    for path in sorted(source.rglob("*")):
        relative = path.relative_to(source)
        if path.is_dir() or relative.parts[0] in ("data", "videos") or relative.parts[:2] == ("meta", "episodes"):
            continue
        if not (built / relative).exists():
            (built / relative).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, built / relative)


def _move_into_place(built: Path, target: Path) -> None:
    if not target.exists():
        os.replace(built, target)
        return
    if _exchange_folders(built, target):
        shutil.rmtree(built)  # now the previous dataset
        return
    previous = target.with_name(target.name + _PREVIOUS_SUFFIX)
    shutil.rmtree(previous, ignore_errors=True)
    os.replace(target, previous)
    os.replace(built, target)  # a crash just before this is repaired by _recover_interrupted_swap
    shutil.rmtree(previous)


def _exchange_folders(a: Path, b: Path) -> bool:
    """Swap two folders in one atomic step (Linux renameat2 RENAME_EXCHANGE); False where the
    system or filesystem cannot."""
    import ctypes
    import errno

    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def _recover_interrupted_swap(root: Path) -> None:
    """Undo the traces of a two-rename swap that was cut off (see `_move_into_place`)."""
    previous = root.with_name(root.name + _PREVIOUS_SUFFIX)
    if not previous.exists():
        return
    if root.exists():
        shutil.rmtree(previous)  # the swap finished; only the clean-up was missed
    elif is_dataset(previous):
        os.replace(previous, root)  # cut off between the renames: the old dataset comes back
