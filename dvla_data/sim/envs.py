"""Simulator environments for replaying demos: LIBERO (via hf-libero) and robosuite.

Both are robosuite environments underneath. `SimEnv` gives the replay code one small interface
and a camera gate. robosuite renders camera observations inside `env.step`, right after a
physics substep, when the scene's kinematics are those of the state *before* that substep. To
render only the frames we keep, and get exactly the pixels a render-every-step replay gets, the
gate can instead *capture* that state (cheap: qpos and mocap poses) and render it later with the
same camera sensor, with no second physics replay.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from dvla_data.sources.demo_files import LIBERO, DemoFile, DemoInputError  # noqa: E402

CAMERAS = ("agentview", "robot0_eye_in_hand")
ASSETS_ENV_VAR = "DVLA_LIBERO_ASSETS"
ASSETS_HELP = (
    f"pass --libero-assets PATH or set {ASSETS_ENV_VAR} to a folder of LIBERO's assets "
    "(the 'assets' folder of the LIBERO repository: scenes/, stable_scanned_objects/, textures/, ...)"
)


class AssetsError(Exception):
    pass


def resolve_libero_assets(path: str | Path | None) -> Path:
    """The LIBERO assets folder from the flag or the environment; never downloaded."""
    chosen = path or os.environ.get(ASSETS_ENV_VAR)
    if not chosen:
        raise AssetsError(f"LIBERO assets are needed and are never downloaded: {ASSETS_HELP}")
    assets = Path(chosen).expanduser().absolute()
    if not assets.is_dir():
        raise AssetsError(f"LIBERO assets folder {assets} does not exist: {ASSETS_HELP}")
    if not (assets / "scenes").is_dir():
        raise AssetsError(f"{assets} is not a LIBERO assets folder (it has no scenes/): {ASSETS_HELP}")
    return assets


def _use_libero_assets(assets: Path) -> None:
    import libero.libero as libero_pkg

    # hf-libero returns this cached path instead of looking for (or downloading) its own assets.
    libero_pkg._assets_path_cache = str(assets)


def simulator_versions() -> dict[str, str]:
    from importlib.metadata import version

    return {name: version(name) for name in ("mujoco", "robosuite", "hf-libero", "lerobot")}


def _quat_to_axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    from robosuite.utils.transform_utils import quat2axisangle

    return np.asarray(quat2axisangle(np.array(quat_xyzw, dtype=np.float64)), dtype=np.float64)


def _joint_pos(obs: dict) -> np.ndarray:
    if "robot0_joint_pos" in obs:
        return np.asarray(obs["robot0_joint_pos"], dtype=np.float64)
    # robosuite's own tasks return only cos/sin of the joints (sampled at the same instant).
    return np.arctan2(obs["robot0_joint_pos_sin"], obs["robot0_joint_pos_cos"])


@dataclass(frozen=True)
class KinematicState:
    """What a camera image depends on: joint positions and mocap poses."""

    qpos: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray


@dataclass
class Observation:
    images: dict[str, np.ndarray]  # camera -> HxWx3 uint8, as robosuite returns it (OpenGL: upside down)
    eef_pos: np.ndarray
    eef_axis_angle: np.ndarray
    gripper_qpos: np.ndarray
    joint_pos: np.ndarray
    camera_state: KinematicState | None = None  # with capture on: the state its images show


class SimEnv:
    """A robosuite environment with gated cameras, reset to recorded states and stepped."""

    def __init__(
        self,
        inner: Any,
        resolution: int,
        reset_model: Callable[[str | None], None],
        set_state: Callable[[np.ndarray], dict],
        keepalive: Any = None,
    ):
        self._inner = inner  # the robosuite environment
        self._reset_model = reset_model
        self._set_state = set_state
        self._keepalive = keepalive  # e.g. LIBERO's wrapper, which owns the env
        self.resolution = resolution
        self.render_enabled = True
        self.capture_enabled = False
        self.frames_rendered = 0
        self._blank = np.zeros((resolution, resolution, 3), dtype=np.uint8)
        self._camera_sensors: dict[str, Callable[[dict], np.ndarray]] = {}
        self._kinematics: KinematicState | None = None  # the state data's kinematics describe
        self._captured: KinematicState | None = None

    # -- camera gate ------------------------------------------------------------------------
    def _gate_cameras(self) -> None:
        for cam in CAMERAS:
            observable = self._inner._observables[f"{cam}_image"]
            render = observable._sensor
            self._camera_sensors[cam] = render

            def gated(obs_cache, render=render):
                if self.render_enabled:
                    self.frames_rendered += 1
                    return render(obs_cache)
                if self.capture_enabled:
                    self._captured = self._kinematics
                return self._blank

            gated.__modality__ = render.__modality__
            observable._sensor = gated
        self._track_kinematics()

    def _track_kinematics(self) -> None:
        # mj_forward computes kinematics for the current qpos; mj_step computes them for the
        # qpos it starts from, then integrates. A camera sensor called after either one sees
        # the state remembered here.
        sim = self._inner.sim
        forward, step = sim.forward, sim.step

        def snapshot() -> KinematicState:
            data = sim.data
            return KinematicState(data.qpos.copy(), data.mocap_pos.copy(), data.mocap_quat.copy())

        def tracked_forward() -> None:
            forward()
            self._kinematics = snapshot()

        def tracked_step() -> None:
            self._kinematics = snapshot()
            step()

        sim.forward, sim.step = tracked_forward, tracked_step

    def render_captured(self, state: KinematicState) -> dict[str, np.ndarray]:
        """Render every camera at a captured state, with the sensors robosuite steps with.
        Leaves the simulation at that state."""
        sim = self._inner.sim
        data = sim.data
        data.qpos[:] = state.qpos
        data.mocap_pos[:] = state.mocap_pos
        data.mocap_quat[:] = state.mocap_quat
        sim.forward()
        self.frames_rendered += len(CAMERAS)
        return {cam: np.asarray(sensor(self._inner._obs_cache)) for cam, sensor in self._camera_sensors.items()}

    # -- stepping -----------------------------------------------------------------------------
    def reset_to(self, state: np.ndarray, model_file: str | None) -> Observation:
        self._reset_model(model_file)
        # A reset rebuilds the simulation and the observables' sensors, so the gate goes back
        # on after each one.
        self._gate_cameras()
        self._captured = None
        return self._observation(self._set_state(state))

    def step(self, action: np.ndarray) -> Observation:
        self._captured = None
        obs, _, _, _ = self._inner.step(np.asarray(action, dtype=np.float64))
        return self._observation(obs)

    def success(self) -> bool:
        return bool(self._inner._check_success())

    @property
    def qpos(self) -> np.ndarray:
        return np.array(self._inner.sim.data.qpos)

    @property
    def qvel(self) -> np.ndarray:
        return np.array(self._inner.sim.data.qvel)

    @property
    def model(self):
        return self._inner.sim.model

    def _observation(self, obs: dict) -> Observation:
        return Observation(
            images={cam: obs[f"{cam}_image"] for cam in CAMERAS},
            eef_pos=np.asarray(obs["robot0_eef_pos"], dtype=np.float64),
            eef_axis_angle=_quat_to_axis_angle(obs["robot0_eef_quat"]),
            gripper_qpos=np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64),
            joint_pos=_joint_pos(obs),
            camera_state=self._captured,
        )

    def close(self) -> None:
        try:
            (self._keepalive or self._inner).close()
        except Exception:  # noqa: BLE001 - EGL teardown errors on close are harmless
            pass


def make_env(demo_file: DemoFile, resolution: int, libero_assets: Path | None) -> SimEnv:
    """Build the environment a demo file was recorded in."""
    if demo_file.layout == LIBERO:
        return _make_libero_env(demo_file, resolution, libero_assets)
    return _make_robosuite_env(demo_file, resolution)


def _make_libero_env(demo_file: DemoFile, resolution: int, libero_assets: Path | None) -> SimEnv:
    if libero_assets is None:
        raise AssetsError(f"{demo_file.path} is a LIBERO file: {ASSETS_HELP}")
    _use_libero_assets(libero_assets)
    from libero.libero.envs.env_wrapper import OffScreenRenderEnv

    bddl_path = _bddl_path(demo_file)
    env = OffScreenRenderEnv(
        bddl_file_name=str(bddl_path),
        camera_names=list(CAMERAS),
        camera_heights=resolution,
        camera_widths=resolution,
    )
    env.seed(0)
    # LIBERO's wrapper resets, then sets the state and refreshes observations (as OpenVLA's script).
    return SimEnv(env.env, resolution, lambda _model_file: env.reset(), env.set_init_state, keepalive=env)


def _bddl_path(demo_file: DemoFile) -> Path:
    # The task definition the demos were recorded with travels in the file; prefer it.
    if demo_file.bddl_file_content:
        # LIBERO reads the task from a path; one file per distinct task, reused across runs.
        digest = hashlib.sha256(demo_file.bddl_file_content.encode()).hexdigest()[:16]
        path = Path(tempfile.gettempdir()) / f"dvla_task_{digest}.bddl"
        if not path.is_file():
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_text(demo_file.bddl_file_content)
            tmp.replace(path)
        return path
    from libero.libero import get_libero_path

    name = demo_file.bddl_file_name or ""
    parts = Path(name).parts
    candidates = [Path(name)]
    if "bddl_files" in parts:
        candidates.append(Path(get_libero_path("bddl_files")).joinpath(*parts[parts.index("bddl_files") + 1 :]))
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise DemoInputError(demo_file.path, f"bddl_file_name {name!r} not found and the file has no bddl_file_content")


def _make_robosuite_env(demo_file: DemoFile, resolution: int) -> SimEnv:
    import robosuite

    kwargs = dict(demo_file.env_kwargs)
    kwargs.update(
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=True,
        camera_names=list(CAMERAS),
        camera_heights=resolution,
        camera_widths=resolution,
        camera_depths=False,
        ignore_done=True,
        reward_shaping=True,
    )
    for unused in ("render_camera", "camera_segmentations", "renderer"):
        kwargs.pop(unused, None)
    try:
        env = robosuite.make(**kwargs)
    except Exception as err:  # robosuite raises many types for bad kwargs
        raise DemoInputError(demo_file.path, f"robosuite.make failed for env_info {demo_file.env_kwargs}: {err}") from err

    # As robosuite's playback_demonstrations_from_hdf5.py: the demo's own model, then its state.
    def reset_model(model_file: str | None) -> None:
        env.reset()
        if model_file:
            env.reset_from_xml_string(env.edit_model_xml(model_file))
            env.sim.reset()

    def set_state(state: np.ndarray) -> dict:
        env.sim.set_state_from_flattened(state)
        env.sim.forward()
        return env._get_observations(force_update=True)

    return SimEnv(env, resolution, reset_model, set_state)
