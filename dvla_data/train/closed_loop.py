"""Closed-loop evaluation in the LIBERO simulator.

Tasks, their bddl files and their fixed initial states come from the installed hf-libero
benchmark (offline); the environment is built by `dvla_data.sim.envs` the way `regenerate`
builds it, and observations are shaped like the dataset's: cameras rendered at the dataset's
resolution and rotated 180 degrees (upright), state as `observation.state` (eef position,
axis-angle, gripper qpos). As in the regenerated data, the scene first settles for 10 gripper-open
no-op steps; then the policy predicts a chunk, its first `execute_steps` actions run, and so on
until success or the step limit.
"""

from __future__ import annotations

import contextlib
import io
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dvla_data.train.policy import Policy

# OpenVLA's per-suite step limits (the longest demo of each suite, plus a margin).
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}


@dataclass
class ClosedLoopConfig:
    suite: str = "libero_object"
    tasks: list[str] | None = None  # task numbers or names within the suite; None: all
    episodes: int = 1  # per task: initial states 0..episodes-1
    max_steps: int | None = None  # None: MAX_STEPS of the suite
    execute_steps: int | None = None  # actions executed per predicted chunk (None: the whole chunk)
    libero_assets: Path | None = None  # None: $DVLA_LIBERO_ASSETS
    settle_steps: int = 10
    fps: int = 20


@dataclass(frozen=True)
class SuiteTask:
    number: int
    name: str
    instruction: str
    bddl: Path
    init_states: np.ndarray


def suite_tasks(suite: str, wanted: list[str] | None) -> list[SuiteTask]:
    with contextlib.redirect_stdout(io.StringIO()):  # the benchmark prints its task order
        from libero.libero import benchmark

        suites = benchmark.get_benchmark_dict()
        if suite not in suites:
            raise ValueError(f"unknown LIBERO suite {suite!r}; known: {', '.join(sorted(suites))}")
        tasks = suites[suite]()
    names = tasks.get_task_names()
    numbers = list(range(len(names)))
    if wanted:
        numbers = []
        for item in wanted:
            if item.isdigit() and int(item) < len(names):
                numbers.append(int(item))
            elif item in names:
                numbers.append(names.index(item))
            else:
                raise ValueError(f"suite {suite} has no task {item!r}; give a number 0..{len(names) - 1} or one of: {', '.join(names)}")
    out = []
    for number in numbers:
        task = tasks.get_task(number)
        states = np.asarray(tasks.get_task_init_states(number))
        out.append(SuiteTask(number, task.name, task.language, Path(tasks.get_task_bddl_file_path(number)), states))
    return out


def make_task_env(task: SuiteTask, resolution: int, libero_assets: Path | None):
    from dvla_data.sim.envs import make_env, resolve_libero_assets
    from dvla_data.sources.demo_files import LIBERO, DemoFile

    assets = resolve_libero_assets(libero_assets)
    spec = DemoFile(path=task.bddl, layout=LIBERO, task=task.instruction, env_name=task.name, demo_keys=(), bddl_file_name=str(task.bddl))
    return make_env(spec, resolution, assets)


def observation_inputs(obs, policy: Policy) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Simulator observation -> (camera feature -> upright image, state) in the dataset's layout."""
    from dvla_data.stages.regenerate import CAMERA_FEATURES, JOINT_FEATURE

    feature_camera = {feature: camera for camera, feature in CAMERA_FEATURES.items()}
    images = {}
    for feature in policy.layout.cameras:
        if feature not in feature_camera:
            raise ValueError(f"the policy reads camera {feature!r}, which LIBERO does not render (it has {', '.join(feature_camera)})")
        images[feature] = np.ascontiguousarray(obs.images[feature_camera[feature]][::-1, ::-1])  # OpenGL order -> upright
    state_feature = policy.run_config["config"]["data"]["state_feature"]
    if state_feature == JOINT_FEATURE:
        state = obs.joint_pos
    else:
        state = np.concatenate([obs.eef_pos, obs.eef_axis_angle, obs.gripper_qpos])
    return images, state


def run_episode(env, policy: Policy, task: SuiteTask, init_state: np.ndarray, config: ClosedLoopConfig, on_step=None) -> tuple[bool, int, list[np.ndarray], np.ndarray]:
    from dvla_data.sim.replay import LIBERO_SETTLE_ACTION

    max_steps = config.max_steps or MAX_STEPS.get(config.suite, 300)
    horizon = policy.tokenizers.fast.time_horizon
    execute = min(config.execute_steps or horizon, horizon)
    obs = env.reset_to(init_state, None)
    for _ in range(config.settle_steps):
        obs = env.step(np.asarray(LIBERO_SETTLE_ACTION))
    images, state = observation_inputs(obs, policy)
    frames, steps, success, first_prefix = [images[policy.layout.cameras[0]]], 0, False, None
    while steps < max_steps and not success:
        prefix = policy.prefix_tokens(images, task.instruction, state)
        first_prefix = prefix if first_prefix is None else first_prefix
        chunk = policy.read_responses(policy.decode_responses(prefix[None]), np.asarray(state)[None]).chunks[0]
        for action in np.clip(chunk[:execute], -1.0, 1.0):  # the controller's action range
            obs = env.step(action)
            steps += 1
            images, state = observation_inputs(obs, policy)
            frames.append(images[policy.layout.cameras[0]])
            if on_step is not None:
                on_step()
            success = env.success()
            if success or steps >= max_steps:
                break
    return success, steps, frames, first_prefix


def write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    height, width = frames[0].shape[:2]
    with av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
        container.mux(stream.encode())
    os.replace(tmp, path)


def run_closed_loop(policy: Policy, config: ClosedLoopConfig, video_dir: Path, progress: Any = None) -> tuple[dict[str, Any], np.ndarray]:
    """Returns the per-task results and the prefix of each episode's first observation."""
    if config.episodes < 1:
        raise ValueError(f"--episodes must be at least 1 for closed-loop evaluation, got {config.episodes}")
    tasks = suite_tasks(config.suite, config.tasks)
    resolution = int(policy.run_config.get("image_shape", [256])[0])
    max_steps = config.max_steps or MAX_STEPS.get(config.suite, 300)
    results, prefixes = [], []
    for task in tasks:
        if config.episodes > len(task.init_states):
            raise ValueError(f"task {task.name} has {len(task.init_states)} initial states, fewer than --episodes {config.episodes}")
        env = make_task_env(task, resolution, config.libero_assets)
        episodes = []
        try:
            for episode in range(config.episodes):
                bar = progress.add_task(f"{task.name[:40]} ep {episode}", total=max_steps) if progress is not None else None
                started = time.perf_counter()
                success, steps, frames, first = run_episode(
                    env, policy, task, task.init_states[episode], config, on_step=(lambda: progress.advance(bar)) if bar is not None else None
                )
                video = video_dir / f"{config.suite}_task{task.number}_ep{episode}_{'success' if success else 'failure'}.mp4"
                write_video(video, frames, config.fps)
                episodes.append({"episode": episode, "success": bool(success), "steps": steps, "video": str(video),
                                 "seconds": round(time.perf_counter() - started, 3)})
                prefixes.append(first)
                if bar is not None:
                    progress.update(bar, completed=max_steps)
        finally:
            env.close()
        rate = float(np.mean([e["success"] for e in episodes]))
        results.append({"task": task.number, "name": task.name, "instruction": task.instruction, "success_rate": rate, "episodes": episodes})
    summary = {
        "suite": config.suite,
        "max_steps": max_steps,
        "execute_steps": min(config.execute_steps or policy.tokenizers.fast.time_horizon, policy.tokenizers.fast.time_horizon),
        "episodes_per_task": config.episodes,
        "image_convention": "rendered at the dataset's resolution, rotated 180 degrees (upright), as the regenerated datasets",
        "tasks": results,
        "success_rate": {r["instruction"]: r["success_rate"] for r in results},
    }
    return summary, np.stack(prefixes)
