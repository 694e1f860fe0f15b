"""Chunk intake alone: the content checks on an answer and the step it takes effect at."""

from __future__ import annotations

import numpy as np
import pytest

from common.exec_config import ExecutorConfig
from common.exec_intake import arrival_step, check_chunk, effect_step, within_horizon
from common.trajectory import Trajectory

CFG = ExecutorConfig()
ROT0 = [1.0, 0, 0, 0, 1.0, 0]


def actions(T_p: int = 16) -> np.ndarray:
    a = np.zeros((T_p, 10))
    a[:, 0:3] = [0.5, 0.0, 0.3]
    a[:, 3:9] = ROT0
    a[:, 9] = 0.5
    return a


def test_good_actions_and_goal_pass_as_float64():
    reason, acts, g = check_chunk(CFG, 7, actions().astype(np.float32), None, [0.1, 0.2, 0.3])
    assert reason is None and acts.dtype == np.float64 and acts.shape == (16, 10)
    assert g.tolist() == [0.1, 0.2, 0.3]
    reason, _, g = check_chunk(CFG, 7, actions(), None, None)
    assert reason is None and np.all(np.isnan(g))  # no goal head


@pytest.mark.parametrize("bad", ["short", "nan", "wire", "text", "none"])
def test_bad_actions_are_invalid(bad):
    a = actions()
    if bad == "short":
        a = a[:-1]
    elif bad == "nan":
        a[3, 1] = np.nan
    elif bad == "wire":
        a[0, 0] = CFG.action_abs_max * 1.01
    elif bad == "text":
        a = "abc"
    elif bad == "none":
        a = None
    assert check_chunk(CFG, 0, a, None, np.zeros(3))[0] == "rejected_invalid"


@pytest.mark.parametrize("goal", [[0.0, 0.0], [np.inf, 0, 0], "x"])
def test_a_bad_goal_is_invalid(goal):
    assert check_chunk(CFG, 0, actions(), None, goal)[0] == "rejected_invalid"


def test_trajectory_checks():
    t = 20
    good = Trajectory.from_keypoints(float(t), actions())
    assert check_chunk(CFG, t, None, good, np.zeros(3))[0] is None
    far = Trajectory.from_keypoints(float(t + 40), actions())
    assert check_chunk(CFG, t, None, far, np.zeros(3))[0] == "rejected_horizon"
    # bad actions are reported as invalid before the horizon is looked at
    assert check_chunk(CFG, t, actions()[:3], far, np.zeros(3))[0] == "rejected_invalid"
    wrong_dim = Trajectory.from_keypoints(float(t), np.zeros((4, 3)))
    assert check_chunk(CFG, t, None, wrong_dim, np.zeros(3))[0] == "rejected_invalid"
    huge = Trajectory.from_keypoints(float(t), actions() * 50)
    assert check_chunk(CFG, t, None, huge, np.zeros(3))[0] == "rejected_invalid"
    assert check_chunk(CFG, t, None, "not a trajectory", np.zeros(3))[0] == "rejected_invalid"


def test_within_horizon_bounds_the_start_and_the_length():
    kp = np.zeros((3, 10))
    assert within_horizon(Trajectory.from_keypoints(9.0, kp), 10, 16)
    assert within_horizon(Trajectory.from_keypoints(26.0, kp), 10, 16)
    assert not within_horizon(Trajectory.from_keypoints(8.5, kp), 10, 16)
    assert not within_horizon(Trajectory.from_keypoints(26.5, kp), 10, 16)
    assert within_horizon(Trajectory.from_keypoints(10.0, np.zeros((65, 10))), 10, 16)  # 64 steps = 4 T_p
    assert not within_horizon(Trajectory.from_keypoints(10.0, np.zeros((66, 10))), 10, 16)


def test_effect_step_without_an_announced_step_is_the_next_step_start():
    assert effect_step(None, CFG, 5, 5.0) == 5 == arrival_step(5.0)
    assert effect_step(None, CFG, 5, 5.3) == 6 == arrival_step(5.3)


def test_effect_step_realtime_waits_for_the_announced_step_or_takes_effect_on_arrival():
    assert effect_step(8, CFG, 5, 5.3) == 8  # early: committed now, takes effect at 8
    assert effect_step(5, CFG, 6, 6.4) == 7  # late: on arrival


def test_effect_step_stepped_is_t_plus_d_or_now_when_past():
    cfg = ExecutorConfig(mode="stepped", stepped_delay=3)
    assert effect_step(13, cfg, 12, 12.0) is None  # held until step 13
    assert effect_step(13, cfg, 13, 13.0) == 13
    assert effect_step(13, cfg, 15, 15.2) == 16  # late: the next step start
    assert effect_step(None, cfg, 11, 11.0) == 11  # abandoned request: now
