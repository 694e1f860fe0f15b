"""Demonstrations with recoveries: the expert corrects from a perturbed state, the recorded labels
are its corrections, and no noise reproduces the clean collection."""

import numpy as np
import pytest

from services.robot_sim import collect as C
from services.robot_sim.expert import DT, Expert, ExpertConfig, PositionNoise, execute_step, rollout

TASK = "pick_place"  # the fastest task; the mechanism is the same for every task


def test_expert_recovers_from_a_push_mid_phase(sims):
    """Push the executed position off the plan for a few steps in the middle of the lift, then
    execute only the expert's own actions: it returns onto the plan and completes the episode."""
    sim = sims[TASK]
    seed = 4
    sim.reset(seed)
    ex = Expert(sim, seed + 7919)
    ticks = int(round(sim.control_hz * DT))
    prev = sim.read_state().as_action()
    push = np.array([0.025, -0.02, 0.03])
    closed, pushed, devs, labels_off_plan = 0, 0, [], 0
    for _ in range(int(np.ceil(sim.time_limit / DT))):
        a = ex.act(prev)
        if a is None:
            break
        devs.append(float(np.linalg.norm(ex.deviation)))
        labels_off_plan += bool(np.any(a[:3] != ex.nominal[:3]))
        e = a
        closed = closed + 1 if a[9] < 0.5 else 0
        # Mid-phase: the gripper has been closed a while and the plan allows perturbing here.
        if pushed < 4 and closed > 8 and ex.perturbable():
            e = a.copy()
            e[:3] += push
            pushed += 1
        execute_step(sim, prev, e, ticks)
        prev = e
    assert pushed == 4
    assert max(devs) > 0.04  # the push took the hand well off the plan ...
    assert labels_off_plan > 4  # ... the expert's actions corrected from there ...
    assert devs[-1] < 1e-4  # ... back onto the plan
    assert sim.success() and not sim.failed()


def test_labels_are_corrections_and_noise_only_where_injected(sims):
    sim = sims[TASK]
    seed, sigma = 6, 0.015
    keep = ExpertConfig().recover_keep
    clean = (sim.reset(seed), rollout(sim, Expert(sim, seed + 7919)))[1]
    sim.reset(seed)
    ep = rollout(sim, Expert(sim, seed + 7919), noise=PositionNoise(sigma, np.random.default_rng(11)))
    assert ep["success"] and clean["success"]
    act, exe, off = ep["action"].astype(np.float64), ep["executed"].astype(np.float64), ep["offset"].astype(np.float64)
    # Only the position is perturbed; rotation and gripper are executed as recorded.
    np.testing.assert_array_equal(exe[:, 3:], act[:, 3:])
    # The injected noise (executed - recorded) is the offset less the expert's correction of the
    # previous one: zero exactly where no offset was applied at this step or the previous one.
    prev_off = np.vstack([np.zeros((1, 3)), off[:-1]])
    np.testing.assert_allclose(exe[:, :3] - act[:, :3], off - keep * prev_off, atol=2e-6)
    quiet = ~np.any(off, axis=1) & ~np.any(prev_off, axis=1)
    np.testing.assert_array_equal(exe[quiet], act[quiet])
    assert 0.2 < ep["noisy_steps"] / ep["steps"] < 0.9
    assert 0.3 * sigma < np.sqrt(np.mean(off[~quiet] ** 2)) < 3 * sigma
    # No noise while the gripper moves (a grasp or a release).
    moving_grip = np.abs(np.diff(act[:, 9], prepend=act[0, 9])) > 1e-6
    assert moving_grip.any() and not np.any(off[moving_grip])
    # Until the carry (whose target follows the object in the hand) the plan is the clean one:
    # executed = plan + offset, label = plan + the kept part of the previous offset.
    z = clean["action"][:, 2]
    c0 = int(np.flatnonzero(clean["action"][:, 9] < 0.5)[0])  # the grasp starts closing
    up = np.diff(z) > 1e-9
    lift0 = c0 + int(np.argmax(up[c0:]))  # the lift starts ...
    k = lift0 + int(np.argmax(~up[lift0:]))  # ... and ends
    assert k > c0 + 5 and np.any(off[c0:k])  # the lift was perturbed
    plan = clean["action"][:k, :3].astype(np.float64)
    np.testing.assert_allclose(exe[:k, :3], plan + off[:k], atol=2e-6)
    np.testing.assert_allclose(act[:k, :3], plan + keep * prev_off[:k], atol=2e-6)
    # The perturbed path stays smooth: the offset moves by at most a few cm/s per step.
    assert np.abs(np.diff(off, axis=0)).max() < 0.02


def test_zero_noise_reproduces_the_clean_collection(tmp_path, sims):
    sim = sims[TASK]
    sim.reset(3)
    a = rollout(sim, Expert(sim, 3 + 7919))
    sim.reset(3)
    b = rollout(sim, Expert(sim, 3 + 7919), noise=PositionNoise(0.0, np.random.default_rng(0)))
    np.testing.assert_array_equal(a["action"], b["action"])
    np.testing.assert_array_equal(a["executed"], a["action"])
    assert b["noisy_steps"] == 0
    ref = C.collect(TASK, 1, tmp_path / "clean", seed=3, progress=False)
    z = C.collect(TASK, 1, tmp_path / "zero", seed=3, progress=False, perturb=0.0)
    all_clean = C.collect(TASK, 1, tmp_path / "cf1", seed=3, progress=False, perturb=0.02, clean_frac=1.0)
    d0 = C.load_dataset(tmp_path / "clean")
    for other, res in ((tmp_path / "zero", z), (tmp_path / "cf1", all_clean)):
        d = C.load_dataset(other)
        for k in ("obs", "action", "goal", "ee_pos"):
            np.testing.assert_array_equal(d[k], d0[k])
        np.testing.assert_array_equal(d["episode_ends"], d0["episode_ends"])
        assert res["perturbed"] == 0 and res["dropped"] == 0 and res["attempts"] == ref["attempts"]
    assert "executed" not in d0 and d0["attrs"]["perturb"] == 0.0
    with pytest.raises(ValueError, match="perturb"):
        C.collect(TASK, 1, tmp_path / "bad", perturb=-0.01, progress=False)
    with pytest.raises(ValueError, match="clean_frac"):
        C.collect(TASK, 1, tmp_path / "bad", perturb=0.01, clean_frac=1.5, progress=False)


def test_perturbed_collection_records_labels_and_counts(tmp_path):
    res = C.collect(TASK, 2, tmp_path / "dart", seed=5, progress=False, perturb=0.015)
    assert res["episodes"] == 2 and res["perturbed"] == 2
    assert res["attempts"] == 2 + res["dropped"] + res["clean_failed"]
    assert 0.0 < res["noisy_step_frac"] < 1.0 and 0.002 < res["deviation_rms"] < 0.05
    d = C.load_dataset(tmp_path / "dart")
    assert d["executed"].shape == d["action"].shape
    assert np.any(d["executed"][:, :3] != d["action"][:, :3])
    np.testing.assert_array_equal(d["executed"][:, 3:], d["action"][:, 3:])
    assert d["attrs"]["perturb"] == pytest.approx(0.015) and d["attrs"]["perturbed_episodes"] == 2


def test_fine_noise_pushes_an_insertions_descent_sideways_and_ends_before_contact(sims, tmp_path):
    """``fine_noise``: horizontal only, on the peg's descent onto the socket, gone by
    ``fine_margin`` above first contact; the clean plan and a task without an insertion are
    untouched."""
    from services.robot_sim.tasks.peg_insertion import SOCKET_H

    sim = sims["peg_insertion"]
    cfg = ExpertConfig()
    for seed in (5, 6):
        sim.reset(seed)
        clean = rollout(sim, Expert(sim, seed + 7919))
        sim.reset(seed)
        ep = rollout(sim, Expert(sim, seed + 7919), fine_noise=PositionNoise(0.003, np.random.default_rng(seed)))
        assert ep["success"] and ep["noisy_steps"] >= 10
        d = ep["executed"] - ep["action"]
        noisy = np.nonzero(np.any(d != 0, axis=1))[0]
        np.testing.assert_array_equal(d[:, 2:], 0.0)  # sideways only: z, rotation and gripper as labelled
        # the clean plan's release height is the inserted TCP height; first contact SOCKET_H above it
        a = clean["action"].astype(np.float64)
        release = int(np.nonzero(np.diff(a[:, 9]) > 0.05)[0][-1])
        contact = a[release, 2] + SOCKET_H
        assert ep["ee_pos"][noisy, 2].min() > contact + cfg.fine_margin - 0.002
        # before the release, the executed plan is back on the hole's axis (under 1 mm)
        np.testing.assert_allclose(ep["executed"][release, :2], a[release, :2], atol=1e-3)
    pick = sims[TASK]
    pick.reset(3)
    plain = rollout(pick, Expert(pick, 3 + 7919))
    pick.reset(3)
    ep = rollout(pick, Expert(pick, 3 + 7919), fine_noise=PositionNoise(0.003, np.random.default_rng(0)))
    assert ep["noisy_steps"] == 0
    np.testing.assert_array_equal(ep["action"], plain["action"])
    with pytest.raises(ValueError, match="no insertion"):
        C.collect(TASK, 1, tmp_path / "bad", perturb_fine=0.003, progress=False)
    with pytest.raises(ValueError, match="perturb_fine"):
        C.collect("peg_insertion", 1, tmp_path / "bad", perturb_fine=-0.001, progress=False)
    for bad in (-1, 21, 2.5, True):  # a dwell is a whole number of steps
        with pytest.raises(ValueError, match="dwell"):
            C.collect("peg_insertion", 1, tmp_path / "bad", dwell=bad, progress=False)
    assert not (tmp_path / "bad").exists()  # refused before anything is written
