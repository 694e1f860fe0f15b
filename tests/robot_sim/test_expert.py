"""Scripted experts: success, motion limits, variation, determinism, keyboard style."""

import numpy as np
import pytest

from services.robot_sim.expert import Expert, rollout, run_expert
from services.robot_sim.tasks import TASK_NAMES

V_MAX, A_MAX = 0.6, 3.0  # COMMON end-effector limits, per axis


def _successes(sim, seeds, style="scripted"):
    eps = [run_expert(sim, s, style) for s in seeds]
    return sum(e["success"] for e in eps), eps


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_succeeds_fast(sims, task):
    ok, eps = _successes(sims[task], range(5))
    assert ok >= 4, f"{task}: {ok}/5"
    for e in eps:
        a = e["action"]
        v = np.diff(a[:, :3], axis=0) / 0.1
        acc = np.diff(v, axis=0) / 0.1
        assert np.abs(v).max() <= V_MAX and np.abs(acc).max() <= A_MAX
        assert np.all((a[:, 9] >= 0) & (a[:, 9] <= 1))
        np.testing.assert_allclose(np.linalg.norm(a[:, 3:6], axis=1), 1.0, atol=1e-5)
        assert e["steps"] * 0.1 <= sims[task].time_limit


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_succeeds_20_seeds(sims, task):
    ok, _ = _successes(sims[task], range(100, 120))
    assert ok >= 19, f"{task}: {ok}/20"


def test_expert_is_deterministic_varied_and_multimodal(sims):
    sim = sims["pick_place"]
    eps = [run_expert(sim, s)["action"] for s in range(4)]
    np.testing.assert_array_equal(run_expert(sim, 2)["action"], eps[2])
    assert len({len(a) for a in eps}) >= 3  # speed / pause variation
    # Across seeds the transport bulges to both sides of the straight line.
    signs = set()
    for a in eps:
        closed = np.flatnonzero(a[:, 9] < 0.5)
        seg = a[closed[0] : closed[-1] + 1, :2]
        d = seg[-1] - seg[0]
        n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        dev = (seg - seg[0]) @ n
        assert np.abs(dev).max() > 0.01  # curved, not straight
        signs.add(np.sign(dev[np.argmax(np.abs(dev))]))
    assert signs == {-1.0, 1.0}


def test_keyboard_expert_axis_aligned(sims):
    sim = sims["pick_place"]
    for seed in range(2):
        e = run_expert(sim, seed, "keyboard")
        assert e["success"]
        dp = np.diff(e["action"][:, :3], axis=0)
        moving = np.abs(dp) > 1e-6
        assert moving.sum(axis=1).max() <= 1  # one key (axis) at a time
        speeds = np.abs(dp[moving.any(axis=1)]).max(axis=1) / 0.1
        # Constant-speed key presses: most moving steps are at the press speed.
        assert np.median(speeds) > 0.06
        assert (~moving.any(axis=1)).sum() > 5  # stops between presses
    with pytest.raises(ValueError, match="style"):
        Expert(sim, 0, "joystick")


def test_rollout_interpolates_actions(sims):
    sim = sims["peg_insertion"]
    sim.reset(2)
    e = rollout(sim, Expert(sim, 1), max_steps=15)
    assert e["steps"] == 15 and e["obs"].shape == (15, sim.obs_dim)
    # The EE follows the commanded targets closely (obs at step k+1 ~ action k).
    err = np.linalg.norm(e["obs"][1:, :3] - e["action"][:-1, :3], axis=1)
    assert err.max() < 0.01


def test_a_missed_insertion_is_pressed_lifted_recentred_and_completed(sims):
    from services.robot_sim.expert import ExpertConfig
    from services.robot_sim.tasks.peg_insertion import HOLE_HALF, PEG_R, SOCKET_H

    sim = sims["peg_insertion"]
    seed = 101
    sim.reset(seed)
    plain = rollout(sim, Expert(sim, seed + 7919))
    sim.reset(seed)
    off = rollout(sim, Expert(sim, seed + 7919, "scripted", ExpertConfig(insert_miss_prob=0.0)))
    np.testing.assert_array_equal(off["action"], plain["action"])  # off: the expert as before
    sim.reset(seed)
    hole = sim.task.hole_xy.copy()
    ep = rollout(sim, Expert(sim, seed + 7919, "scripted", ExpertConfig(insert_miss_prob=1.0)))
    assert ep["success"] and len(ep["action"]) > len(plain["action"])
    a = ep["action"].astype(np.float64)
    release = int(np.nonzero(np.diff(a[:, 9]) > 0.05)[0][-1])  # the gripper opens over the hole
    z_in = a[release, 2]  # the TCP with the peg inserted
    assert float(np.linalg.norm(a[release, :2] - hole)) < 0.004
    # before that, the hand was down at the socket's top (the peg's bottom on it: SOCKET_H above
    # the inserted height, less the press) while off the hole by more than the clearance
    at_top = np.nonzero(a[:release, 2] < z_in + SOCKET_H + 0.001)[0]
    miss = [i for i in at_top if np.linalg.norm(a[i, :2] - hole) > HOLE_HALF - PEG_R + 0.002]
    assert miss, "no off-centre touch-down before the insertion"
    # and it lifted from there before re-centring
    assert a[miss[-1] : release, 2].max() > a[miss[-1], 2] + 0.01


def test_a_dwell_holds_the_hand_still_before_the_close_and_the_final_descent(sims):
    from services.robot_sim.expert import ExpertConfig

    sim = sims["peg_insertion"]
    seed, n = 102, 4
    sim.reset(seed)
    plain = rollout(sim, Expert(sim, seed + 7919))["action"].astype(np.float64)
    sim.reset(seed)
    ep = rollout(sim, Expert(sim, seed + 7919, "scripted", ExpertConfig(dwell=n)))
    a = ep["action"].astype(np.float64)
    assert ep["success"] and len(a) == len(plain) + 2 * n  # one dwell at the grasp, one above the socket
    close = int(np.nonzero(np.diff(a[:, 9]) < -0.05)[0][0])  # the last step before the close
    # it and the n - 1 before it repeat the grasp point, the gripper open
    assert np.abs(a[close - n + 1 : close + 1, :3] - a[close - n, :3]).max() < 1e-9
    assert np.all(a[close - n : close + 1, 9] == a[0, 9])
    # up to the close the episode is the plain one, held n steps longer at the grasp point
    np.testing.assert_array_equal(a[: close - n + 1], plain[: close - n + 1])

    # and n more still steps with the peg held high (above the socket, before the descent)
    def held_still(x):
        still = np.all(np.abs(np.diff(x[:, :3], axis=0)) < 1e-9, axis=1)
        return int(np.sum(still & (x[1:, 2] > a[close, 2] + 0.01) & (x[1:, 9] < 0.5)))

    assert held_still(a) == held_still(plain) + n
