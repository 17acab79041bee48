import numpy as np
import pytest

from dvla_data.stages.noop_filter import NoopFilter

IDLE_OPEN = np.array([0, 0, 0, 0, 0, 0, -1.0])
IDLE_CLOSE = np.array([0, 0, 0, 0, 0, 0, 1.0])
MOVE = np.array([0.3, 0, 0, 0, 0, 0, -1.0])
STILL = np.zeros(9)
MOVING = np.full(9, 0.01)


def test_openvla_first_action_uses_norm_alone():
    f = NoopFilter("openvla")
    assert f.is_noop(IDLE_OPEN, None, MOVING)
    assert f.is_noop(IDLE_CLOSE, None, MOVING)
    assert not f.is_noop(MOVE, None, STILL)


def test_openvla_keeps_gripper_toggles():
    f = NoopFilter("openvla")
    assert f.is_noop(IDLE_OPEN, MOVE, STILL)
    assert not f.is_noop(IDLE_CLOSE, MOVE, STILL)  # gripper closes: kept
    assert f.is_noop(IDLE_CLOSE, IDLE_CLOSE, STILL)


def test_openvla_threshold_is_on_arm_norm():
    f = NoopFilter("openvla")
    tiny = np.array([5e-5, 0, 0, 0, 0, 0, -1.0])
    small = np.array([2e-4, 0, 0, 0, 0, 0, -1.0])
    assert f.is_noop(tiny, MOVE, STILL)
    assert not f.is_noop(small, MOVE, STILL)


def test_at_rest_needs_a_still_simulation():
    f = NoopFilter("at-rest", rest_velocity=1e-3)
    assert not f.is_noop(IDLE_OPEN, MOVE, MOVING)  # zero action while the arm still moves: kept
    assert f.is_noop(IDLE_OPEN, MOVE, STILL)
    assert not f.is_noop(MOVE, None, STILL)


def test_off_keeps_everything_and_unknown_is_refused():
    assert not NoopFilter("off").is_noop(IDLE_OPEN, None, STILL)
    with pytest.raises(ValueError, match="unknown no-op filter"):
        NoopFilter("sometimes")
