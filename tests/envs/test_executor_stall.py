"""The shared Cartesian executor's stall rule on scripted hand states: blocked, pushed back, or pushing as intended.

The states stand for what a hand does against a contact (no simulator decides it here; the blocked
hand in the real simulator is tested in test_keyframe_executor.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from pointact.envs.executor import ExecutorError, KeyPose
from pointact.envs.metaworld.executor import MetaWorldExecutor, MetaWorldExecutorConfig

WORKSPACE = (np.array([-0.5, 0.4, 0.05]), np.array([0.5, 1.0, 0.3]))
START = np.array([0.0, 0.6, 0.15])
GOAL = START + np.array([0.0, 0.1, 0.0])  # 10 cm ahead, level: a straight push


def _drive(step_m: float, steps: int) -> MetaWorldExecutor:
    """Command toward GOAL while the hand moves ``step_m`` per step along +y (negative: back)."""
    # no offset limit: these scripted hands follow no mocap target (the limit is tested in the simulator)
    ex = MetaWorldExecutor(WORKSPACE, MetaWorldExecutorConfig(max_target_offset_m=0.0))
    ex.start(KeyPose(GOAL), np.r_[START, 1.0])
    for k in range(steps):
        action = ex.command(np.r_[START + np.array([0.0, step_m * k, 0.0]), 1.0])
        assert action is not None and action[1] > 0  # still pushing toward the goal
    return ex


def test_a_hand_that_does_not_move_is_blocked():
    with pytest.raises(ExecutorError, match=r"short of keypose .*: blocked$") as err:
        _drive(0.0, 40)
    assert err.value.kind == "unreachable"


def test_a_hand_that_loses_ground_is_pushed_back():
    with pytest.raises(ExecutorError, match=r"pushed back$") as err:
        _drive(-0.001, 40)
    assert err.value.kind == "unreachable"


def test_a_hand_that_still_closes_in_slowly_goes_on_pushing():
    ex = _drive(0.0003, 60)  # 0.3 mm per step: an object in contact moves with it, slowly
    assert ex.active and ex.contact_reaches == 0


def test_a_hand_held_just_short_is_reached_in_contact_after_the_contact_window():
    """A keypose 1-2 cm off a constrained path (a lever's arc) is met in contact: with
    ``contact_stall_steps`` it counts as reached after that many steps, not the whole stall window."""

    def steps_to_reach(cfg: MetaWorldExecutorConfig) -> int:
        ex = MetaWorldExecutor(WORKSPACE, cfg)
        ex.start(KeyPose(GOAL), np.r_[START, 1.0])
        held = np.r_[GOAL - np.array([0.0, 0.015, 0.0]), 1.0]  # 1.5 cm short, not moving
        for k in range(1, 100):
            if ex.command(held) is None:
                assert ex.contact_reaches == 1
                return k
        raise AssertionError("never counted as reached in contact")

    assert steps_to_reach(MetaWorldExecutorConfig(stall_steps=15, contact_stall_steps=0)) == 16
    assert steps_to_reach(MetaWorldExecutorConfig(stall_steps=15, contact_stall_steps=5)) == 6
