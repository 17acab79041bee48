"""Whole pipelines from one YAML config: stages in order, each fed the previous dataset.

A pipeline config (schema: `schemas/pipeline.schema.json`) names its stages and their settings:

    name: libero
    out: ../outputs/libero          # relative to the config file; default outputs/<name>
    stages:
      - regenerate: {raw: ../../shared/libero/raw/libero_object}
      - subgoals: {chunk: 5}
      - annotate: {labeler: heuristic}
      - fit-fast: {horizon: 5}

Every stage writes its own output folder `<out>/<NN>-<stage>` and is recorded in
`<out>/pipeline_state.json` with a fingerprint of its settings and its input (the upstream
stage's fingerprint, or the raw files' names, sizes and modification times). A re-run skips
stages whose fingerprint is unchanged and redoes every stage downstream of a change; `--from`
forces a restart at a stage. A killed run resumes: finished stages are skipped and an
interrupted regenerate/ingest continues demo by demo (annotate, from its label cache).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from dvla_data import __version__, lerobot_io
from dvla_data.executors import LOCAL, make_executor
from dvla_data.reports import schema_errors

STATE_FILE = "pipeline_state.json"
PIPELINES_DIR = Path(__file__).resolve().parents[1] / "pipelines"  # the repository's pipelines/
DEMO_PIPELINE = PIPELINES_DIR / "robosuite_lift.yaml"
BUILTIN_LIFT = "builtin:robosuite-lift"  # the robosuite Lift human demos shipped with robosuite


class PipelineConfigError(ValueError):
    """A pipeline config that cannot be read or does not fit its schema."""


@dataclass(frozen=True)
class StageSpec:
    index: int
    kind: str
    settings: dict[str, Any]

    @property
    def id(self) -> str:
        return f"{self.index:02d}-{self.kind}"


@dataclass(frozen=True)
class Pipeline:
    name: str
    out: Path
    stages: list[StageSpec]
    source: Path | None = None  # the config file

    def stage(self, name: str) -> StageSpec:
        for spec in self.stages:
            if name in (spec.id, spec.kind):
                return spec
        raise PipelineConfigError(f"no stage {name!r} in pipeline {self.name!r}: it has {', '.join(s.id for s in self.stages)}")


# Settings that are paths, per stage kind: resolved against the config file's folder.
_PATH_SETTINGS = {"regenerate": ("raw", "libero_assets"), "ingest": ("paths", "config"), "annotate": ("replay_file", "cache_dir")}


def load_pipeline(path: Path, out: Path | None = None) -> Pipeline:
    path = Path(path)
    try:
        mapping = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise PipelineConfigError(f"{path}: cannot read the pipeline config: {err}") from err
    return pipeline_from_mapping(mapping, base=path.parent.absolute(), out=out, source=path)


def pipeline_from_mapping(mapping: Any, base: Path, out: Path | None = None, source: Path | None = None) -> Pipeline:
    where = source or "pipeline config"
    errors = schema_errors(mapping, "pipeline")
    if errors:
        raise PipelineConfigError(f"{where}: " + "; ".join(errors))
    stages = []
    for index, entry in enumerate(mapping["stages"]):
        (kind, settings), = entry.items()
        settings = dict(settings or {})
        for key in _PATH_SETTINGS.get(kind, ()):
            if key in settings:
                settings[key] = _resolve_paths(settings[key], base)
        stages.append(StageSpec(index=index, kind=kind, settings=settings))
    if stages[0].kind not in SOURCE_STAGES:
        raise PipelineConfigError(f"{where}: stages[0] is {stages[0].kind!r}; a pipeline starts with {' or '.join(SOURCE_STAGES)}")
    for spec in stages[1:]:
        if spec.kind in SOURCE_STAGES:
            raise PipelineConfigError(f"{where}: stages[{spec.index}] ({spec.kind}) can only be the first stage")
    for spec in stages[:-1]:
        if spec.kind == "fit-fast":
            raise PipelineConfigError(f"{where}: stages[{spec.index}] fit-fast writes a tokenizer, not a dataset: it must be the last stage")
    if out is not None:
        chosen_out = Path(out)
    elif "out" in mapping:
        chosen_out = Path(_resolve_paths(mapping["out"], base))
    else:
        chosen_out = Path("outputs") / mapping["name"]
    return Pipeline(name=mapping["name"], out=Path(chosen_out).absolute(), stages=stages, source=source)


def _resolve_paths(value: Any, base: Path) -> Any:
    if isinstance(value, list):
        return [_resolve_paths(v, base) for v in value]
    if isinstance(value, Mapping) or value == BUILTIN_LIFT:
        return value
    path = Path(str(value)).expanduser()
    return str(path if path.is_absolute() else (base / path).resolve())


# -- stages -------------------------------------------------------------------------------------
@dataclass
class StageResult:
    ok: bool
    out: Path | None
    report: dict[str, Any]
    is_dataset: bool = True


@dataclass(frozen=True)
class StageContext:
    input: Path | None  # the upstream stage's dataset
    out: Path
    executor: Any
    resume: bool  # an earlier run of this very stage (same fingerprint) was interrupted
    progress: Any = None


def _run_regenerate(settings: dict[str, Any], ctx: StageContext) -> StageResult:
    from dvla_data.stages.regenerate import RegenerateConfig, RegenerateStage

    values = dict(settings)
    if values.get("raw") == BUILTIN_LIFT:
        from dvla_data.sources.demo_files import robosuite_lift_demo_file

        values["raw"] = robosuite_lift_demo_file()
    for key in ("raw", "libero_assets"):
        if values.get(key) is not None:
            values[key] = Path(values[key])
    config = RegenerateConfig(out=ctx.out, overwrite=not ctx.resume, resume=ctx.resume, **values)
    outcome = RegenerateStage(config).run(executor=ctx.executor, progress=ctx.progress)
    return StageResult(ok=outcome.ok, out=outcome.out, report=outcome.report)


def _run_ingest(settings: dict[str, Any], ctx: StageContext) -> StageResult:
    from dvla_data.stages.ingest import IngestConfig, IngestStage

    ingest_config = settings["config"]  # a config file, or the mapping inline
    overrides = dict(paths=[Path(p) for p in settings["paths"]], out=ctx.out, overwrite=not ctx.resume, resume=ctx.resume)
    if isinstance(ingest_config, str):
        config = IngestConfig.from_yaml(Path(ingest_config), **overrides)
    else:
        config = IngestConfig.from_mapping(ingest_config, **overrides)
    outcome = IngestStage(config).run(executor=ctx.executor, progress=ctx.progress)
    return StageResult(ok=outcome.ok, out=outcome.out, report=outcome.report)


def _run_subgoals(settings: dict[str, Any], ctx: StageContext) -> StageResult:
    from dvla_data.stages.subgoals import SubgoalConfig, SubgoalStage

    outcome = SubgoalStage(SubgoalConfig(dataset=ctx.input, out=ctx.out, overwrite=True, **settings)).run()
    return StageResult(ok=True, out=outcome.out, report=outcome.report)


def _run_annotate(settings: dict[str, Any], ctx: StageContext) -> StageResult:
    from dvla_data.stages.annotate import AnnotateConfig, AnnotateStage

    values = dict(settings)
    for key in ("replay_file", "cache_dir"):
        if values.get(key) is not None:
            values[key] = Path(values[key])
    # The label cache lives beside the pipeline's outputs, so a re-run or a resumed run after a
    # change upstream still finds the labels it paid for.
    values.setdefault("cache_dir", ctx.out.parent / "annotate-cache")
    outcome = AnnotateStage(AnnotateConfig(dataset=ctx.input, out=ctx.out, overwrite=True, **values)).run(progress=ctx.progress)
    return StageResult(ok=outcome.ok, out=outcome.out, report=outcome.report)


def _run_fit_fast(settings: dict[str, Any], ctx: StageContext) -> StageResult:
    from dvla_data.stages.fit_fast import FitFastConfig, FitFastStage

    outcome = FitFastStage(FitFastConfig(dataset=ctx.input, out=ctx.out, **settings)).run(progress=ctx.progress)
    return StageResult(ok=outcome.ok, out=outcome.out, report=outcome.report, is_dataset=False)


STAGE_RUNNERS: dict[str, Callable[[dict[str, Any], StageContext], StageResult]] = {
    "regenerate": _run_regenerate,
    "ingest": _run_ingest,
    "subgoals": _run_subgoals,
    "annotate": _run_annotate,
    "fit-fast": _run_fit_fast,
}
SOURCE_STAGES = ("regenerate", "ingest")
SHARDED_STAGES = SOURCE_STAGES  # run their shards (demos, recordings) on the executor


# -- fingerprints -------------------------------------------------------------------------------
def _digest(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def source_digest(spec: StageSpec) -> str:
    """Names, sizes and modification times of a source stage's raw inputs."""
    settings = spec.settings
    if spec.kind == "regenerate":
        roots = [settings["raw"]]
    else:
        roots = list(settings["paths"]) + ([settings["config"]] if isinstance(settings["config"], str) else [])
    listing = []
    for root in roots:
        if root == BUILTIN_LIFT:
            from dvla_data.sources.demo_files import robosuite_lift_demo_file

            root = robosuite_lift_demo_file()
        root = Path(root)
        files = sorted(p for p in root.rglob("*") if p.is_file()) if root.is_dir() else [root]
        for path in files:
            stat = path.stat() if path.exists() else None
            listing.append((str(path), stat.st_size if stat else None, stat.st_mtime_ns if stat else None))
    return _digest(listing)


def stage_fingerprint(spec: StageSpec, upstream: str | None) -> str:
    # Executor settings (workers, Ray) are not part of it: they never change the output.
    settings = {k: v for k, v in spec.settings.items() if k != "workers"}
    source = source_digest(spec) if spec.kind in SOURCE_STAGES else upstream
    return _digest({"stage": spec.kind, "settings": settings, "input": source, "dvla_data": __version__})


# -- running ------------------------------------------------------------------------------------
@dataclass
class StageRecord:
    id: str
    kind: str
    status: str  # ran | skipped | failed
    fingerprint: str
    out: str | None
    seconds: float
    report: dict[str, Any]


@dataclass
class PipelineOutcome:
    pipeline: Pipeline
    stages: list[StageRecord] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return len(self.stages) == len(self.pipeline.stages) and all(s.status != "failed" for s in self.stages)

    @property
    def ran(self) -> list[str]:
        return [s.kind for s in self.stages if s.status == "ran"]

    @property
    def skipped(self) -> list[str]:
        return [s.kind for s in self.stages if s.status == "skipped"]


class PipelineRunner:
    """Runs a pipeline's stages in order, skipping those whose fingerprint is unchanged."""

    def __init__(self, pipeline: Pipeline, executor: str = LOCAL, address: str | None = None, workers: int | None = None):
        self.pipeline = pipeline
        self.executor_kind, self.address, self.workers = executor, address, workers

    def _executor(self, spec: StageSpec):
        workers = self.workers or int(spec.settings.get("workers", 1))
        return make_executor(self.executor_kind, workers=workers, address=self.address)

    def run(self, start_from: str | None = None, progress: Any = None, on_stage: Callable[[StageRecord], None] | None = None) -> PipelineOutcome:
        pipeline = self.pipeline
        pipeline.out.mkdir(parents=True, exist_ok=True)
        state_path = pipeline.out / STATE_FILE
        state = json.loads(state_path.read_text()) if state_path.exists() else {"stages": {}}
        forced_from = pipeline.stage(start_from).index if start_from else None
        outcome = PipelineOutcome(pipeline)
        upstream_fp: str | None = None
        upstream_out: Path | None = None
        for spec in pipeline.stages:
            fingerprint = stage_fingerprint(spec, upstream_fp)
            out = pipeline.out / spec.id
            previous = state["stages"].get(spec.id, {})
            forced = forced_from is not None and spec.index >= forced_from
            unchanged = previous.get("fingerprint") == fingerprint and previous.get("status") == "done" and out.exists()
            started = time.perf_counter()
            if unchanged and not forced:
                record = StageRecord(spec.id, spec.kind, "skipped", fingerprint, str(out), 0.0, previous.get("report", {}))
            else:
                resume = previous.get("fingerprint") == fingerprint and previous.get("status") == "started" and not forced
                state["stages"][spec.id] = {"fingerprint": fingerprint, "status": "started"}
                lerobot_io.write_json_atomic(state_path, state)
                ctx = StageContext(
                    input=upstream_out,
                    out=out,
                    executor=self._executor(spec) if spec.kind in SHARDED_STAGES else None,
                    resume=resume and spec.kind in SHARDED_STAGES,
                    progress=progress,
                )
                settings = {k: v for k, v in spec.settings.items() if k != "workers"} if spec.kind in SHARDED_STAGES else spec.settings
                result = STAGE_RUNNERS[spec.kind](settings, ctx)
                status = "ran" if result.ok else "failed"
                record = StageRecord(spec.id, spec.kind, status, fingerprint, str(result.out) if result.out else None,
                                     round(time.perf_counter() - started, 3), result.report)
                state["stages"][spec.id] = {"fingerprint": fingerprint, "status": "done" if result.ok else "failed",
                                            "out": record.out, "report": result.report}
                lerobot_io.write_json_atomic(state_path, state)
            outcome.stages.append(record)
            if on_stage is not None:
                on_stage(record)
            if record.status == "failed":
                break
            upstream_fp, upstream_out = fingerprint, Path(record.out) if record.out else None
        lerobot_io.write_json_atomic(pipeline.out / "pipeline_report.json", pipeline_report(outcome))
        return outcome


def pipeline_report(outcome: PipelineOutcome) -> dict[str, Any]:
    return {
        "pipeline": outcome.pipeline.name,
        "config": str(outcome.pipeline.source) if outcome.pipeline.source else None,
        "out": str(outcome.pipeline.out),
        "ok": outcome.ok,
        "stages": [
            {"id": s.id, "stage": s.kind, "status": s.status, "fingerprint": s.fingerprint, "out": s.out, "seconds": s.seconds}
            for s in outcome.stages
        ],
    }
