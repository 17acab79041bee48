"""The run config: model sizes, what goes into a sequence, training and decoding settings.

Read from YAML (`configs/tiny.yaml` is the default); unknown keys and wrong types are errors that
name the key, so a typo never silently trains something else.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, get_type_hints

import yaml

CONFIGS_DIR = Path(__file__).resolve().parent / "configs"
DEFAULT_CONFIG = CONFIGS_DIR / "tiny.yaml"


@dataclass
class ModelSection:
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    mlp_ratio: int = 4
    dropout: float = 0.0


@dataclass
class DataSection:
    cameras: list[str] | None = None
    subgoal: bool = True
    reasoning: bool = True
    subgoal_camera: str | None = None
    state_feature: str = "observation.state"
    action_feature: str = "action"
    text_vocab_size: int = 512
    state_bins: int = 256
    max_instruction_tokens: int = 48
    max_reasoning_tokens: int = 32
    max_action_tokens: int = 96
    frame_stride: int = 1
    holdout: float = 0.1


@dataclass
class TrainSection:
    steps: int = 1000
    batch_size: int = 8
    lr: float = 1e-3
    min_lr: float = 1e-4
    warmup_steps: int = 100
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    prefix_mask: bool = True
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 250


@dataclass
class DecodeSection:
    steps: int = 16
    refresh_every: int = 1


@dataclass
class RunConfig:
    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    train: TrainSection = field(default_factory=TrainSection)
    decode: DecodeSection = field(default_factory=DecodeSection)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, payload: dict[str, Any], source: str = "config") -> "RunConfig":
        if not isinstance(payload, dict):
            raise ValueError(f"{source}: expected a mapping with sections {', '.join(f.name for f in fields(cls))}")
        sections = {f.name: f for f in fields(cls)}
        unknown = sorted(set(payload) - set(sections))
        if unknown:
            raise ValueError(f"{source}: unknown section(s) {', '.join(unknown)}; known: {', '.join(sections)}")
        built = {}
        for name, section_field in sections.items():
            section_type = section_field.default_factory
            built[name] = _section(section_type, payload.get(name) or {}, f"{source}: {name}")
        return cls(**built)


def _section(section_type: type, values: dict[str, Any], where: str):
    if not isinstance(values, dict):
        raise ValueError(f"{where}: expected a mapping")
    hints = get_type_hints(section_type)
    known = {f.name for f in dataclasses.fields(section_type)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    for key, value in values.items():
        if not _fits(value, hints[key]):
            raise ValueError(f"{where}.{key}: {value!r} is not a {hints[key]}")
    return section_type(**{k: (float(v) if hints[k] is float else v) for k, v in values.items()})


def _fits(value: Any, hint: Any) -> bool:
    text = str(hint)
    if value is None:
        return "None" in text
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if "list[str]" in text:
        return isinstance(value, list) and all(isinstance(v, str) for v in value)
    if "str" in text:
        return isinstance(value, str)
    return True


def load_config(path: Path | None = None) -> RunConfig:
    path = Path(path) if path is not None else DEFAULT_CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"config {path} does not exist (shipped configs: {', '.join(p.name for p in sorted(CONFIGS_DIR.glob('*.yaml')))})")
    try:
        payload = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ValueError(f"{path}: not valid YAML ({err})") from err
    return RunConfig.from_dict(payload, str(path))
