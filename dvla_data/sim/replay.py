"""Open-loop replay of a recorded demo, the way OpenVLA regenerated LIBERO.

Reset to the demo's first state, let the scene settle, then execute the recorded actions,
skipping no-ops (they are neither executed nor recorded). Each kept step records the
observation *before* its action.

Two modes share one loop, so they cannot drift apart:
- `physics`: cameras off; decides the no-op mask and success, measures replay fidelity, and
  captures the simulation state each kept observation's images show; `render_kept` then renders
  only those, for successful demos, with no second physics replay.
- `every`: renders every step and decides the mask on the way (OpenVLA's script; the baseline).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dvla_data.sim.envs import CAMERAS, Observation, SimEnv
from dvla_data.sources.demo_files import Demo
from dvla_data.stages.noop_filter import NoopFilter

PHYSICS, EVERY = "physics", "every"
LIBERO_SETTLE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # gripper-open no-op


@dataclass(frozen=True)
class ReplaySettings:
    noop_filter: NoopFilter
    settle_steps: int
    settle_action: tuple[float, ...] = LIBERO_SETTLE_ACTION


@dataclass
class Fidelity:
    """How far the replay drifts from the recorded states, at each kept step."""

    max_object_pos_error_m: float = 0.0
    final_object_pos_error_m: float = 0.0
    max_robot_joint_error_rad: float = 0.0
    final_robot_joint_error_rad: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: round(float(v), 6) for k, v in self.__dict__.items()}


@dataclass
class ReplayResult:
    keep: np.ndarray  # bool per recorded action
    success: bool
    fidelity: Fidelity | None
    frames: dict[str, list] = field(default_factory=dict)  # per kept step: images or camera states, state, action

    @property
    def noops(self) -> int:
        return int((~self.keep).sum())


class _FidelityProbe:
    """Indices of robot joints and free-body positions in qpos, to compare with recorded states."""

    def __init__(self, env: SimEnv, state_dim: int):
        import mujoco

        model = env.model
        self.nq = int(model.nq)
        self.usable = state_dim == 1 + model.nq + model.nv
        self.robot = []
        self.objects = []
        for j in range(model.njnt):
            name = model.joint(j).name
            adr = int(model.jnt_qposadr[j])
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                self.objects.append(slice(adr, adr + 3))
            elif name.startswith("robot0_joint"):
                self.robot.append(adr)

    def errors(self, qpos: np.ndarray, recorded_state: np.ndarray) -> tuple[float, float]:
        recorded = recorded_state[1 : 1 + self.nq]
        obj = max((float(np.linalg.norm(qpos[s] - recorded[s])) for s in self.objects), default=0.0)
        robot = float(np.abs(qpos[self.robot] - recorded[self.robot]).max()) if self.robot else 0.0
        return obj, robot


def replay(
    env: SimEnv,
    demo: Demo,
    settings: ReplaySettings,
    mode: str,
    on_step: Callable[[], None] | None = None,
) -> ReplayResult:
    """Replay `demo` in `env`. PHYSICS records kept steps without images, but with the state each
    observation's images show (`render_kept` renders them later); EVERY renders every step."""
    if mode not in (PHYSICS, EVERY):
        raise ValueError(f"unknown replay mode {mode!r}")
    actions, states = demo.actions, demo.states
    keep = np.zeros(len(actions), dtype=bool)
    probe = _FidelityProbe(env, states.shape[1])
    fidelity = Fidelity() if probe.usable else None
    frames: dict[str, list] = {}

    env.render_enabled = mode == EVERY
    env.capture_enabled = mode == PHYSICS
    obs = env.reset_to(states[0], demo.model_file)
    for _ in range(settings.settle_steps):
        obs = env.step(np.asarray(settings.settle_action))

    last_kept: np.ndarray | None = None
    for t, action in enumerate(actions):
        keep[t] = not settings.noop_filter.is_noop(action, last_kept, env.qvel)
        if not keep[t]:
            continue
        last_kept = action
        _record(frames, obs, action, t)
        if fidelity is not None:
            obj, robot = probe.errors(env.qpos, states[t])
            fidelity.max_object_pos_error_m = max(fidelity.max_object_pos_error_m, obj)
            fidelity.max_robot_joint_error_rad = max(fidelity.max_robot_joint_error_rad, robot)
            fidelity.final_object_pos_error_m, fidelity.final_robot_joint_error_rad = obj, robot
        obs = env.step(action)
        if on_step is not None:
            on_step()
    return ReplayResult(keep=keep, success=env.success(), fidelity=fidelity, frames=frames)


def render_kept(env: SimEnv, result: ReplayResult, on_frame: Callable[[], None] | None = None) -> None:
    """Fill in the images of a PHYSICS replay's kept steps from their captured states."""
    for state in result.frames.pop("camera_state"):
        images = env.render_captured(state)
        for cam in CAMERAS:
            result.frames.setdefault(cam, []).append(_upright(images[cam]))
        if on_frame is not None:
            on_frame()


def _upright(image: np.ndarray) -> np.ndarray:
    # robosuite renders in OpenGL order (bottom row first): rotate 180 degrees to upright,
    # the convention of the public LeRobot / openpi LIBERO datasets.
    return np.ascontiguousarray(image[::-1, ::-1])


def _record(frames: dict[str, list], obs: Observation, action: np.ndarray, step: int) -> None:
    if obs.camera_state is not None:
        frames.setdefault("camera_state", []).append(obs.camera_state)
    else:
        for cam in CAMERAS:
            frames.setdefault(cam, []).append(_upright(obs.images[cam]))
    frames.setdefault("state", []).append(np.concatenate([obs.eef_pos, obs.eef_axis_angle, obs.gripper_qpos]))
    frames.setdefault("joint_pos", []).append(obs.joint_pos)
    frames.setdefault("action", []).append(np.asarray(action))
    frames.setdefault("source_step", []).append(step)
