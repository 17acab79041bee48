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
