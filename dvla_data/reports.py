"""Reports: validated against the JSON Schemas in `schemas/`, and printed as tables."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema

SCHEMAS_DIR = Path(__file__).resolve().parents[1] / "schemas"  # the repository's schemas/


@cache
def load_schema(name: str) -> dict[str, Any]:
    return json.loads((SCHEMAS_DIR / f"{name}.schema.json").read_text())


def validate_report(report: Any, schema: str) -> None:
    """Raise jsonschema.ValidationError, naming the offending key, if `report` breaks `schema`."""
    jsonschema.validate(report, load_schema(schema))


def schema_errors(payload: Any, schema: str) -> list[str]:
    """Every way `payload` breaks `schema`, each prefixed by the offending key's path
    (e.g. `stages[2].subgoals.chunk`)."""
    validator = jsonschema.Draft202012Validator(load_schema(schema))
    messages = []
    for error in sorted(validator.iter_errors(payload), key=lambda e: list(map(str, e.absolute_path))):
        messages.append(f"{json_path(error.absolute_path)}: {error.message}")
    return messages


def json_path(parts) -> str:
    path = ""
    for part in parts:
        path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else str(part))
    return path or "(top level)"


def regenerate_table(report: dict[str, Any]):
    from rich.table import Table

    table = Table(title="regenerate")
    for column in ("task", "demos", "kept", "failed replay", "errors", "no-ops dropped", "frames"):
        table.add_column(column, justify="left" if column == "task" else "right")
    for row in report["tasks"] + [{"task": "total", **report["totals"]}]:
        table.add_row(
            row["task"], *(str(row[k]) for k in ("demos", "kept", "failed_replay", "errors", "noops_dropped", "frames"))
        )
    return table


def fidelity_table(report: dict[str, Any]):
    from rich.table import Table

    versions = ", ".join(f"{k} {v}" for k, v in report["versions"].items())
    table = Table(title=f"replay fidelity vs recorded states ({versions})")
    table.add_column("demo", overflow="fold")  # file names are long: fold, never cut
    for column in ("status", "max object err (m)", "final object err (m)", "max joint err (rad)"):
        table.add_column(column)
    for demo in report["demos"]:
        fid = demo.get("fidelity") or {}
        table.add_row(
            f"{Path(demo['source_file']).name}:{demo['demo_key']}",
            demo["status"],
            *(f"{fid[k]:.4f}" if k in fid else "-" for k in ("max_object_pos_error_m", "final_object_pos_error_m", "max_robot_joint_error_rad")),
        )
    return table


def stage_summary(kind: str, report: dict[str, Any]) -> str:
    """One line with a stage report's headline numbers (for the pipeline summary)."""
    totals = report.get("totals", {})
    if kind in ("regenerate", "ingest"):
        return ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in totals.items())
    if kind == "annotate":
        return ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in totals.items() if not isinstance(v, dict))
    if kind == "fit-fast":
        tokens = report.get("tokens_per_chunk", {})
        return (f"compression {report.get('compression_ratio', 0):.2f}x, {tokens.get('mean', 0):.1f} tokens/chunk (max {tokens.get('max', 0)}), "
                f"decode failures {report.get('decode_failures')}")
    if kind == "subgoals":
        keys = ("chunk", "seed", "camera", "frames", "clamped_frames")
        return ", ".join(f"{k.replace('_', ' ')} {report[k]}" for k in keys if k in report)
    return ""


def pipeline_table(outcome):
    from rich.table import Table

    table = Table(title=f"pipeline {outcome.pipeline.name}")
    for column in ("stage", "status", "seconds", "summary", "output"):
        table.add_column(column, overflow="fold")
    for stage in outcome.stages:
        table.add_row(stage.id, stage.status, f"{stage.seconds:.1f}", stage_summary(stage.kind, stage.report), stage.out or "-")
    return table
