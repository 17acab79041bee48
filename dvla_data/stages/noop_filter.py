"""Which recorded actions are no-ops, and so neither replayed nor recorded.

`openvla` is the test of OpenVLA's LIBERO regeneration script (the one behind the published
256x256 LIBERO datasets). `at-rest` adds that the simulation must also be still: human
teleoperation demos (robosuite) send exact zeros while the arm is still moving, and dropping
those steps changes the trajectory enough to fail the task.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OPENVLA = "openvla"
AT_REST = "at-rest"
OFF = "off"
FILTERS = (OPENVLA, AT_REST, OFF)


@dataclass(frozen=True)
class NoopFilter:
    kind: str = OPENVLA
    arm_threshold: float = 1e-4  # norm of the arm part of the action
    rest_velocity: float = 1e-3  # norm of all joint velocities, for `at-rest`

    def __post_init__(self) -> None:
        if self.kind not in FILTERS:
            raise ValueError(f"unknown no-op filter {self.kind!r}: choose one of {', '.join(FILTERS)}")

    def is_noop(self, action: np.ndarray, last_kept: np.ndarray | None, qvel: np.ndarray) -> bool:
        """`last_kept` is the last action kept so far (None before the first); `qvel` the
        simulation's joint velocities before this action."""
        if self.kind == OFF:
            return False
        idle = float(np.linalg.norm(action[:-1])) < self.arm_threshold
        if last_kept is not None:
            # A gripper toggle is never a no-op.
            idle = idle and action[-1] == last_kept[-1]
        if idle and self.kind == AT_REST:
            idle = float(np.linalg.norm(qvel)) < self.rest_velocity
        return idle
