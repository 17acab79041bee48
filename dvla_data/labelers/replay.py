"""`replay`: labels read back from the `annotations.jsonl` of an earlier run (reproducibility,
audits). A segment is matched by episode and frame span; a segment the file does not have,
or one whose task differs, is a failure naming both, never a guess."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dvla_data.labelers.base import Labeler, LabelerError, LabelerOptions, SegmentRequest

ANNOTATIONS_FILE = Path("meta") / "dvla" / "annotations.jsonl"


class ReplayLabeler(Labeler):
    name = "replay"
    needs_images = False
    cacheable = False

    def __init__(self, replay_file: Path):
        self.replay_file = Path(replay_file)
        self._records: dict[tuple[int, int, int], dict[str, Any]] = {}
        models = set()
        try:
            lines = self.replay_file.read_text().splitlines()
        except FileNotFoundError:
            raise ValueError(f"--replay-file {self.replay_file}: no such file") from None
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                key = (int(record["episode_index"]), int(record["start_frame"]), int(record["end_frame"]))
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
                raise ValueError(f"{self.replay_file}:{number}: not an annotation record ({type(err).__name__}: {err})") from None
            if record.get("status") == "labeled":
                self._records[key] = record
                models.add(record.get("model"))
        self._model = ", ".join(sorted(m for m in models if m)) or None

    @classmethod
    def from_options(cls, options: LabelerOptions) -> "ReplayLabeler":
        if options.replay_file is not None:
            return cls(options.replay_file)
        if options.dataset is not None and (Path(options.dataset) / ANNOTATIONS_FILE).is_file():
            return cls(Path(options.dataset) / ANNOTATIONS_FILE)
        raise ValueError("the replay labeler needs --replay-file (an annotations.jsonl written by an earlier run)")

    @property
    def model(self) -> str | None:
        return self._model

    def settings(self) -> dict[str, Any]:
        return {"replay_file": str(self.replay_file.absolute())}

    def label(self, request: SegmentRequest) -> dict[str, Any]:
        key = (request.episode_index, request.start_frame, request.end_frame)
        record = self._records.get(key)
        if record is None:
            raise LabelerError(
                f"{self.replay_file} has no label for episode {request.episode_index} frames "
                f"{request.start_frame}-{request.end_frame} (was it written with the same --segment-seconds?)"
            )
        if record.get("task") not in (None, request.task):
            raise LabelerError(
                f"{self.replay_file}: episode {request.episode_index} has task {record['task']!r} there, "
                f"{request.task!r} in this dataset"
            )
        return {"subtask": record["text"]}
