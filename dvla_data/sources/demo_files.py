"""Raw simulator demonstrations in HDF5: LIBERO's layout and robosuite's / robomimic's.

LIBERO (`scripts/create_dataset.py`): `data` attrs `problem_info` (JSON with the language
instruction), `bddl_file_name`, `bddl_file_content`, `env_args`; per demo `actions`, `states`,
attrs `model_file`, `init_state`.
robosuite human demos (`collect_human_demonstrations.py`) and robomimic: `data` attrs `env_info`
(JSON kwargs of `robosuite.make`) or `env_args` (robomimic: `{"env_name", "env_kwargs"}`); per
demo `actions`, `states`, attr `model_file`.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

LIBERO = "libero"
ROBOSUITE = "robosuite"

# Language instructions for robosuite tasks, whose files carry none.
ROBOSUITE_INSTRUCTIONS = {
    "Lift": "lift the red cube",
    "Stack": "stack the red cube on the green cube",
    "NutAssembly": "fit the nuts onto the pegs",
    "NutAssemblySquare": "fit the square nut onto the square peg",
    "NutAssemblyRound": "fit the round nut onto the round peg",
    "PickPlace": "place each object into its bin",
    "PickPlaceCan": "place the can into its bin",
    "Door": "open the door",
    "Wipe": "wipe the table clean",
    "TwoArmLift": "lift the pot with both arms",
    "TwoArmHandover": "hand the hammer over to the other arm",
}


class DemoInputError(Exception):
    """Bad input, with the file (and demo, and field) it is about."""

    def __init__(self, path: Path | str, message: str, demo: str | None = None):
        self.path = str(path)
        self.demo = demo
        self.message = message
        where = f"{self.path}" + (f" [{demo}]" if demo else "")
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class DemoFile:
    """One raw demo file: how to build its environment, its task, its demos."""

    path: Path
    layout: str  # LIBERO or ROBOSUITE
    task: str
    env_name: str
    demo_keys: tuple[str, ...]
    bddl_file_name: str | None = None  # LIBERO
    bddl_file_content: str | None = None  # LIBERO
    env_kwargs: dict[str, Any] = field(default_factory=dict)  # robosuite.make kwargs
    errors: tuple[DemoInputError, ...] = ()  # demos present but unusable


@dataclass(frozen=True)
class Demo:
    file: Path
    key: str
    actions: np.ndarray  # (T, A)
    states: np.ndarray  # (T, 1 + nq + nv) flattened MuJoCo states, recorded before each action
    model_file: str | None


def _demo_sort_key(key: str) -> tuple[int, str]:
    match = re.search(r"(\d+)$", key)
    return (int(match.group(1)) if match else -1, key)


def _attr_str(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def find_demo_files(raw: Path) -> list[Path]:
    """A file, or the HDF5 files of a folder (sorted, recursively)."""
    raw = Path(raw)
    if raw.is_file():
        return [raw]
    if raw.is_dir():
        files = sorted(p for p in raw.rglob("*") if p.suffix in (".hdf5", ".h5") and p.is_file())
        if not files:
            raise DemoInputError(raw, "folder holds no .hdf5 demo files")
        return files
    raise DemoInputError(raw, "no such file or folder")


def open_demo_file(path: Path) -> DemoFile:
    """Read a file's layout, task and demo list; raise DemoInputError naming what is wrong."""
    path = Path(path)
    try:
        handle = h5py.File(path, "r")
    except OSError as err:
        raise DemoInputError(path, f"not a readable HDF5 file ({err})") from err
    with handle:
        if "data" not in handle:
            raise DemoInputError(path, "unknown layout: no 'data' group (expected LIBERO or robosuite demos)")
        data = handle["data"]
        attrs = {k: _attr_str(v) for k, v in data.attrs.items()}
        keys = sorted((k for k in data.keys() if isinstance(data[k], h5py.Group)), key=_demo_sort_key)
        if not keys:
            raise DemoInputError(path, "no demos under 'data'")
        errors = []
        usable = []
        for key in keys:
            missing = [name for name in ("actions", "states") if name not in data[key]]
            if missing:
                errors.append(DemoInputError(path, f"missing dataset(s) {', '.join(missing)}", demo=key))
            else:
                usable.append(key)
        common = dict(path=path, demo_keys=tuple(usable), errors=tuple(errors))
        if "bddl_file_name" in attrs or "problem_info" in attrs:
            return _libero_file(path, attrs, common)
        if "env_info" in attrs or "env_args" in attrs:
            return _robosuite_file(path, attrs, common)
        raise DemoInputError(
            path, "unknown layout: 'data' has neither LIBERO attrs (bddl_file_name, problem_info) nor robosuite ones (env_info, env_args)"
        )


def _json_attr(path: Path, attrs: dict[str, str], name: str) -> dict[str, Any]:
    try:
        return json.loads(attrs[name])
    except (KeyError, json.JSONDecodeError) as err:
        raise DemoInputError(path, f"data attribute {name!r} is missing or not JSON ({err})") from err


def _libero_file(path: Path, attrs: dict[str, str], common: dict[str, Any]) -> DemoFile:
    problem = _json_attr(path, attrs, "problem_info")
    task = problem.get("language_instruction")
    if not task:
        raise DemoInputError(path, "problem_info has no language_instruction")
    if "bddl_file_name" not in attrs and "bddl_file_content" not in attrs:
        raise DemoInputError(path, "data attrs have neither bddl_file_name nor bddl_file_content")
    return DemoFile(
        layout=LIBERO,
        task=" ".join(task.split()),
        env_name=attrs.get("env_name", problem.get("problem_name", "libero")),
        bddl_file_name=attrs.get("bddl_file_name"),
        bddl_file_content=attrs.get("bddl_file_content"),
        **common,
    )


def _robosuite_file(path: Path, attrs: dict[str, str], common: dict[str, Any]) -> DemoFile:
    if "env_info" in attrs:
        kwargs = _json_attr(path, attrs, "env_info")
    else:  # robomimic
        env_args = _json_attr(path, attrs, "env_args")
        kwargs = {"env_name": env_args.get("env_name"), **env_args.get("env_kwargs", {})}
    env_name = kwargs.get("env_name") or attrs.get("env")
    if not env_name:
        raise DemoInputError(path, "env_info names no env_name")
    kwargs["env_name"] = env_name
    task = ROBOSUITE_INSTRUCTIONS.get(env_name, env_name)
    return DemoFile(layout=ROBOSUITE, task=task, env_name=env_name, env_kwargs=kwargs, **common)


def load_demo(path: Path, key: str) -> Demo:
    try:
        with h5py.File(path, "r") as handle:
            group = handle["data"][key]
            actions = np.asarray(group["actions"][()], dtype=np.float64)
            states = np.asarray(group["states"][()], dtype=np.float64)
            model_file = _attr_str(group.attrs["model_file"]) if "model_file" in group.attrs else None
    except (OSError, KeyError) as err:
        raise DemoInputError(path, f"cannot read demo ({err})", demo=key) from err
    if actions.ndim != 2 or len(actions) == 0:
        raise DemoInputError(path, f"'actions' has shape {actions.shape}, expected (T, action_dim)", demo=key)
    if states.ndim != 2 or len(states) != len(actions):
        raise DemoInputError(path, f"'states' has shape {states.shape}, expected ({len(actions)}, state_dim)", demo=key)
    if not np.isfinite(actions).all():
        raise DemoInputError(path, "'actions' holds NaN or inf", demo=key)
    return Demo(file=Path(path), key=key, actions=actions, states=states, model_file=model_file)


def robosuite_lift_demo_file() -> Path:
    """robosuite's three Lift human demonstrations, shipped inside the robosuite package."""
    import importlib.util

    spec = importlib.util.find_spec("robosuite")
    return Path(spec.origin).parent / "models" / "assets" / "demonstrations" / "lift" / "demo.hdf5"
