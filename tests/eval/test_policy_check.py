"""The checkpoint diagnostic: open-loop error and jitter on a dataset, closed-loop rollouts."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from tests.conftest import ROOT


def test_policy_check_reports_open_and_closed_loop(tmp_path):
    data, ck = tmp_path / "d", tmp_path / "ck"
    lago = [sys.executable, "-m", "lago.cli"]
    subprocess.run(
        [*lago, "collect", "--task", "pick_place", "--episodes", "2", "--out", str(data), "--json"],
        cwd=ROOT,
        check=True,
        capture_output=True,
        timeout=120,
    )
    subprocess.run(
        [
            *lago,
            "train",
            "--task",
            "pick_place",
            "--variant",
            "dp",
            "--data",
            str(data),
            "--steps",
            "5",
            "--down-dims",
            "16,32",
            "--out",
            str(ck),
            "--threads",
            "1",
            "--no-progress",
            "--json",
        ],
        cwd=ROOT,
        check=True,
        capture_output=True,
        timeout=120,
    )
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "lago.eval.policy_check",
            str(ck),
            "--data",
            str(data),
            "--episodes",
            "1",
            "--windows",
            "5",
            "--replay-demos",
            "2",
            "--no-progress",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    ol = out["open_loop"]
    assert ol["windows"] > 0 and ol["pos_err_m"] > 0 and ol["demo_jitter_m"] > 0
    # the demonstrations' own actions, replayed with the check's execution, do the task
    assert out["replay_demos"] == {"episodes": 2, "sr": 1.0, "seeds_from": 0}
    cl = out["closed_loop"]
    assert (cl["episodes"], cl["sr"], cl["t_a"]) == (1, 0.0, 8)  # 5 training steps cannot pick a cube
    # what the policy saw, against the training range, per observation component
    assert set(cl["obs_max_abs_norm"]) == {"ee_pos", "ee_rot6d", "gripper", "cube_pos", "cube_rot6d", "pad_pos"}
    assert 0.0 <= cl["obs_out_of_range_frac"] <= 1.0


def test_closed_loop_condition_is_the_previous_chunks_unexecuted_actions():
    """``condition``: a la_cfg chunk after the episode's first is conditioned on the previous
    chunk's actions from T_a on (the committed plan at δ = 0); without it, on nothing."""
    from lago.eval.policy_check import closed_loop
    from services.inference.policy import Policy

    policy = Policy.load(ROOT / "checkpoints" / "pick_place_la_cfg")
    T_a, T_f = 8, policy.cfg.n_future_steps
    calls: list = []
    predict = policy.predict

    def recording(obs, future, **kw):
        acts, goal = predict(obs, future, **kw)
        calls.append((None if future is None else np.array(future), acts))
        return acts, goal

    policy.predict = recording
    for condition in (True, False):
        calls.clear()
        closed_loop(policy, "pick_place", 1, seed=5000, T_a=T_a, condition=condition)
        assert len(calls) >= 3 and calls[0][0] is None
        for (fut, _), (_, prev) in zip(calls[1:], calls[:-1]):
            if condition:
                np.testing.assert_array_equal(fut, prev[T_a : T_a + T_f])
            else:
                assert fut is None


def test_closed_loop_samples_with_the_ddim_steps_asked_for():
    from lago.eval.policy_check import closed_loop, main
    from services.inference.policy import Policy

    policy = Policy.load(ROOT / "checkpoints" / "pick_place_la_cfg")
    seen: list = []
    predict = policy.predict

    def recording(obs, future, **kw):
        seen.append(kw.get("num_steps"))
        return predict(obs, future, **kw)

    policy.predict = recording
    closed_loop(policy, "pick_place", 1, seed=5000, num_steps=2)
    assert seen and set(seen) == {2} and 2 in policy._samplers
    assert (
        main(
            [
                str(ROOT / "checkpoints" / "pick_place_la_cfg"),
                "--task",
                "pick_place",
                "--episodes",
                "1",
                "--ddim-steps",
                "0",
            ]
        )
        == 2
    )
