"""Labelers by name: the built-in ones and those third-party packages register under the
entry-point group `dvla_data.labelers`, e.g. in the plugin's pyproject.toml:

    [project.entry-points."dvla_data.labelers"]
    my-vlm = "my_package.labeler:MyLabeler"

The entry point names a `Labeler` subclass (built with `from_options(LabelerOptions)`) or a
callable taking `LabelerOptions` and returning a `Labeler`.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any, Callable

from dvla_data.labelers.base import Labeler, LabelerOptions

ENTRY_POINT_GROUP = "dvla_data.labelers"
BUILTIN = {
    "openai": "dvla_data.labelers.openai:OpenAILabeler",
    "heuristic": "dvla_data.labelers.heuristic:HeuristicLabeler",
    "replay": "dvla_data.labelers.replay:ReplayLabeler",
}


class UnknownLabelerError(ValueError):
    pass


def _plugin_entry_points() -> dict[str, Any]:
    # Built-in names win: a plugin cannot silently replace `openai` or `heuristic`.
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP) if ep.name not in BUILTIN}


def available_labelers() -> list[str]:
    return [*BUILTIN, *sorted(_plugin_entry_points())]


def _load(target: str) -> Any:
    import importlib

    module, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module), attribute)


def create_labeler(name: str, options: LabelerOptions | None = None) -> Labeler:
    """The labeler called `name`, configured from `options`."""
    options = options or LabelerOptions()
    if name in BUILTIN:
        factory: Any = _load(BUILTIN[name])
    else:
        plugins = _plugin_entry_points()
        if name not in plugins:
            raise UnknownLabelerError(
                f"unknown labeler {name!r}: available are {', '.join(available_labelers())} "
                f"(third-party labelers register under the entry-point group {ENTRY_POINT_GROUP!r})"
            )
        try:
            factory = plugins[name].load()
        except Exception as err:  # noqa: BLE001 - a broken plugin is the user's to fix: say which
            raise UnknownLabelerError(f"labeler {name!r} ({plugins[name].value}) failed to load: {type(err).__name__}: {err}") from err
    build: Callable[[LabelerOptions], Any] = factory.from_options if isinstance(factory, type) and issubclass(factory, Labeler) else factory
    labeler = build(options)
    if not isinstance(labeler, Labeler):
        raise UnknownLabelerError(f"labeler {name!r} gave a {type(labeler).__name__}, not a dvla_data.labelers.Labeler")
    return labeler
