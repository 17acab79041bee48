"""`regenerate`: replay raw LIBERO / robosuite demos in simulation into one LeRobot dataset.

Per demo, in a worker process: a camera-less replay decides the no-op mask and success,
measures fidelity and captures the simulation state each kept observation shows (physics is
several times cheaper than rendering); then only successful demos' kept steps are rendered,
from those states, with no second replay. Each kept demo becomes a
one-episode dataset in the staging folder with a result record beside it, so a killed run
resumes demo by demo; at the end the episodes are merged in input order and published whole.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvla_data import lerobot_io
from dvla_data.executors import LocalExecutor, ShardFailure
from dvla_data.reports import validate_report
from dvla_data.sources.demo_files import LIBERO, DemoFile, DemoInputError, find_demo_files, load_demo, open_demo_file
from dvla_data.stages.noop_filter import AT_REST, OPENVLA, NoopFilter
from dvla_data.stages.sharded import ShardedOutcome, ShardedRun

AUTO = "auto"
IMAGE_CONVENTION = (
    "upright: robosuite's OpenGL-order renders rotated by 180 degrees (img[::-1, ::-1]), "
    "as in the public LeRobot and openpi LIBERO datasets"
)
CAMERA_FEATURES = {"agentview": "observation.images.image", "robot0_eye_in_hand": "observation.images.wrist_image"}
STATE_NAMES = ["eef_pos_x", "eef_pos_y", "eef_pos_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z", "gripper_qpos_left", "gripper_qpos_right"]
ACTION_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
JOINT_FEATURE = "observation.joint_positions"
KEPT, FAILED_REPLAY, ERROR = "kept", "failed_replay", "error"


@dataclass
class RegenerateConfig:
    raw: Path
    out: Path
    resolution: int = 256
    noop_filter: str = AUTO  # auto: openvla for LIBERO files, at-rest for robosuite files
    rest_velocity: float = 1e-3
    settle_steps: int | None = None  # None: 10 for LIBERO (as OpenVLA), 0 for robosuite
    libero_assets: Path | None = None
    workers: int = 1
    render_every_step: bool = False  # OpenVLA's single render-everything pass (the baseline)
    overwrite: bool = False
    resume: bool = False

    def fingerprint(self) -> dict[str, Any]:
        """The settings that change the output (a resumed run must match them)."""
        keys = ("raw", "resolution", "noop_filter", "rest_velocity", "settle_steps")
        return {k: str(getattr(self, k)) for k in keys}


@dataclass(frozen=True)
class DemoJob:
    index: int
    file: DemoFile
    demo_key: str
    config: RegenerateConfig
    staging: Path
    progress: Any = None  # a multiprocessing queue, or None

    def filter(self) -> NoopFilter:
        kind = self.config.noop_filter
        if kind == AUTO:
            kind = OPENVLA if self.file.layout == LIBERO else AT_REST
        return NoopFilter(kind=kind, rest_velocity=self.config.rest_velocity)

    def settle_steps(self) -> int:
        if self.config.settle_steps is not None:
            return self.config.settle_steps
        return 10 if self.file.layout == LIBERO else 0

    @property
    def episode_dir(self) -> Path:
        return self.staging / "episodes" / f"{self.index:06d}"

    @property
    def result_path(self) -> Path:
        return self.staging / "results" / f"{self.index:06d}.json"


def dataset_spec(resolution: int, fps: int, num_joints: int = 7) -> lerobot_io.DatasetSpec:
    features = {key: lerobot_io.video_feature(resolution, resolution) for key in CAMERA_FEATURES.values()}
    features["observation.state"] = lerobot_io.vector_feature(STATE_NAMES)
    features[JOINT_FEATURE] = lerobot_io.vector_feature([f"joint_{i + 1}" for i in range(num_joints)])
    features["action"] = lerobot_io.vector_feature(ACTION_NAMES)
    features["source_step"] = lerobot_io.scalar_feature("int64")
    return lerobot_io.DatasetSpec(fps=fps, features=features, robot_type="panda")


def controller_fps(demo_file: DemoFile) -> int:
    return int(demo_file.env_kwargs.get("control_freq", 20))


# -- worker side ------------------------------------------------------------------------------
_ENVS: dict[tuple[str, int], Any] = {}


def _env_for(job: DemoJob):
    from dvla_data.sim.envs import make_env, resolve_libero_assets

    key = (str(job.file.path), job.config.resolution)
    if key not in _ENVS:
        for env in _ENVS.values():  # one simulator per worker: demos arrive grouped by file
            env.close()
        _ENVS.clear()
        assets = resolve_libero_assets(job.config.libero_assets) if job.file.layout == LIBERO else None
        _ENVS[key] = make_env(job.file, job.config.resolution, assets)
    return _ENVS[key]


def _report_progress(job: DemoJob, *message: Any) -> None:
    if job.progress is not None:
        job.progress.put((job.index, *message))


def _job_record(job: DemoJob) -> dict[str, Any]:
    return {"index": job.index, "source_file": str(job.file.path), "demo_key": job.demo_key, "task": job.file.task}


def process_demo(job: DemoJob) -> dict[str, Any]:
    """Replay one demo; write its episode dataset if kept. Returns its result record."""
    from dvla_data.sim.replay import EVERY, PHYSICS, ReplaySettings, render_kept, replay

    record = _job_record(job)
    started = time.perf_counter()
    try:
        demo = load_demo(job.file.path, job.demo_key)
        env = _env_for(job)
        settings = ReplaySettings(noop_filter=job.filter(), settle_steps=job.settle_steps())
        record.update(noop_filter=settings.noop_filter.kind, raw_steps=len(demo.actions))
        tick = lambda: _report_progress(job, "advance", 1)  # noqa: E731
        env.frames_rendered = 0
        if job.config.render_every_step:
            _report_progress(job, "start", "render every step", len(demo.actions))
            result = replay(env, demo, settings, EVERY, on_step=tick)
        else:
            _report_progress(job, "start", "physics", len(demo.actions))
            result = replay(env, demo, settings, PHYSICS, on_step=tick)
            if result.success:
                _report_progress(job, "start", "render", int(result.keep.sum()))
                render_kept(env, result, on_frame=tick)
        record.update(noops_dropped=result.noops, fidelity=result.fidelity.as_dict() if result.fidelity else None)
        if not result.success:
            record.update(status=FAILED_REPLAY, frames=0)
        else:
            frames = _episode_arrays(result.frames)
            spec = dataset_spec(job.config.resolution, controller_fps(job.file), frames[JOINT_FEATURE].shape[1])
            with lerobot_io.fresh_dir(job.episode_dir) as root:
                lerobot_io.write_dataset(root, spec, iter([(frames, job.file.task)]))
            record.update(status=KEPT, frames=len(frames["action"]), camera_renders=env.frames_rendered)
    except DemoInputError as err:
        record.update(status=ERROR, error=err.message)
    except Exception as err:  # noqa: BLE001 - one bad demo must not stop the others
        record.update(status=ERROR, error=f"{type(err).__name__}: {err}")
    record["seconds"] = round(time.perf_counter() - started, 3)
    lerobot_io.write_json_atomic(job.result_path, record)
    _report_progress(job, "done")
    return record


def _episode_arrays(frames: dict[str, list]) -> dict[str, Any]:
    # Cameras stay lists of per-frame images (the writer takes those): stacking them would fill
    # an episode-sized array for nothing.
    arrays: dict[str, Any] = {feature: frames[cam] for cam, feature in CAMERA_FEATURES.items()}
    arrays["observation.state"] = np.asarray(frames["state"], dtype=np.float32)
    arrays[JOINT_FEATURE] = np.asarray(frames["joint_pos"], dtype=np.float32)
    arrays["action"] = np.asarray(frames["action"], dtype=np.float32)
    arrays["source_step"] = np.asarray(frames["source_step"], dtype=np.int64).reshape(-1, 1)
    return arrays


# -- driver side ------------------------------------------------------------------------------
class RegenerateStage:
    """Raw demo files -> one LeRobot dataset, plus `meta/dvla/regenerate_report.json`."""

    name = "regenerate"

    def __init__(self, config: RegenerateConfig):
        self.config = config

    def run(self, executor: LocalExecutor | None = None, progress: Any = None) -> ShardedOutcome:
        config = self.config
        executor = executor or LocalExecutor(config.workers)
        started = time.perf_counter()
        files, file_errors = self._discover()
        if any(f.layout == LIBERO for f in files):
            from dvla_data.sim.envs import resolve_libero_assets

            resolve_libero_assets(config.libero_assets)  # fail before any work, with the fix
        run = ShardedRun(self.name, config.out, overwrite=config.overwrite, resume=config.resume)
        report = run.published_report()
        if report is not None:
            return ShardedOutcome(out=run.output.out, report=report, errors=report["errors"])
        run.check_settings(config.fingerprint())

        jobs = [
            DemoJob(index=i, file=f, demo_key=key, config=config, staging=run.staging)
            for i, (f, key) in enumerate((f, key) for f in files for key in f.demo_keys)
        ]
        ordered = run.run_shards(
            executor, process_demo, jobs, finished=_finished, failed=_failed,
            names={job.index: f"demo {job.index}" for job in jobs}, overall="demos", progress=progress,
        )
        errors = file_errors + [_error_entry(r) for r in ordered if r["status"] == ERROR]
        report = build_report(config, files, ordered, errors, time.perf_counter() - started)
        kept = [r for r in ordered if r["status"] == KEPT]
        if not kept:
            return ShardedOutcome(out=None, report=report, errors=errors or [{"error": "no demo was kept"}])
        out = run.publish([jobs[r["index"]].episode_dir for r in kept], lambda root: self._write_metadata(root, files, kept, report))
        return ShardedOutcome(out=out, report=report, errors=errors)

    def _discover(self) -> tuple[list[DemoFile], list[dict[str, Any]]]:
        files, errors = [], []
        for path in find_demo_files(self.config.raw):
            try:
                demo_file = open_demo_file(path)
            except DemoInputError as err:
                errors.append({"source_file": err.path, "demo_key": err.demo, "error": err.message})
                continue
            errors.extend({"source_file": e.path, "demo_key": e.demo, "error": e.message} for e in demo_file.errors)
            files.append(demo_file)
        fps = {controller_fps(f) for f in files}
        if len(fps) > 1:
            raise DemoInputError(self.config.raw, f"files have different control frequencies {sorted(fps)}: regenerate them separately")
        return files, errors

    def _write_metadata(self, root: Path, files: list[DemoFile], kept: list[dict], report: dict) -> None:
        from dvla_data.sim.envs import CAMERAS

        lerobot_io.write_meta_json(root, "regenerate_report", report)
        lerobot_io.write_meta_json(
            root,
            "episodes",
            [
                {"episode_index": i, "source_file": r["source_file"], "demo_key": r["demo_key"], "task": r["task"]}
                for i, r in enumerate(kept)
            ],
        )
        lerobot_io.write_meta_json(
            root,
            "dataset",
            {
                "made_by": "dvla-data regenerate",
                "image_convention": IMAGE_CONVENTION,
                "cameras": {CAMERA_FEATURES[cam]: cam for cam in CAMERAS},
                "state": {"observation.state": STATE_NAMES, JOINT_FEATURE: "robot joint positions (rad)"},
                "action": "recorded action (OSC_POSE delta: xyz, rotation, gripper -1 open / +1 close)",
                "source_step": "index of the frame's action in the raw demo",
                "settings": self.config.fingerprint(),
            },
        )


def _finished(job: DemoJob, record: dict[str, Any]) -> bool:
    """A demo an earlier, interrupted run finished (half-done ones are redone)."""
    same_demo = (record["source_file"], record["demo_key"]) == (str(job.file.path), job.demo_key)
    return same_demo and (record["status"] != KEPT or lerobot_io.is_dataset(job.episode_dir))


def _failed(job: DemoJob, failure: ShardFailure) -> dict[str, Any]:
    return {**_job_record(job), "status": ERROR, "error": failure.error, "attempts": failure.attempts, "seconds": 0.0}


def _error_entry(record: dict[str, Any]) -> dict[str, Any]:
    return {"source_file": record["source_file"], "demo_key": record["demo_key"], "error": record["error"]}


def build_report(config, files, records, errors, seconds) -> dict[str, Any]:
    from dvla_data.sim.envs import simulator_versions

    tasks: dict[str, dict[str, Any]] = {}
    for f in files:
        tasks.setdefault(f.task, {"task": f.task, "files": [], "demos": 0, "kept": 0, "failed_replay": 0, "errors": 0, "noops_dropped": 0, "frames": 0})
        tasks[f.task]["files"].append(str(f.path))
    for r in records:
        row = tasks[r["task"]]
        row["demos"] += 1
        row["kept"] += r["status"] == KEPT
        row["failed_replay"] += r["status"] == FAILED_REPLAY
        row["errors"] += r["status"] == ERROR
        row["noops_dropped"] += r.get("noops_dropped", 0)
        row["frames"] += r.get("frames", 0)
    totals = {k: sum(row[k] for row in tasks.values()) for k in ("demos", "kept", "failed_replay", "errors", "noops_dropped", "frames")}
    report = {
        "stage": "regenerate",
        "settings": {**config.fingerprint(), "workers": config.workers, "render_every_step": config.render_every_step},
        "versions": simulator_versions(),
        "tasks": list(tasks.values()),
        "totals": totals,
        "demos": records,
        "errors": errors,
        "seconds": round(seconds, 3),
    }
    validate_report(report, "regenerate_report")
    return report

