"""Dataset collection: zarr layout, round trip, goal labels, CLI behaviour."""

import json

import numpy as np
import pytest

from services.robot_sim import collect as C


def test_goal_labels_definition():
    # Two episodes: gripper closes at local step 2 and opens at 4 in the first; never in the second.
    g = np.array([1, 1, 0, 0, 1, 1, 1, 1, 1], float)
    action = np.zeros((9, 10))
    action[:, 9] = g
    ee = np.arange(27, dtype=float).reshape(9, 3)
    goal = C.goal_labels(action, ee, np.array([6, 9]))
    np.testing.assert_array_equal(goal[0], ee[2])
    np.testing.assert_array_equal(goal[1], ee[2])
    np.testing.assert_array_equal(goal[2], ee[4])  # strictly after the step
    np.testing.assert_array_equal(goal[3], ee[4])
    np.testing.assert_array_equal(goal[4], ee[5])  # no later event: final position
    np.testing.assert_array_equal(goal[5], ee[5])
    np.testing.assert_array_equal(goal[6:], ee[[8, 8, 8]])
    with pytest.raises(ValueError, match="episode_ends"):
        C.goal_labels(action, ee, np.array([6, 12]))
    with pytest.raises(ValueError, match="action"):
        C.goal_labels(np.zeros((9, 9)), ee, np.array([9]))


def test_collect_round_trip(tmp_path):
    out = tmp_path / "pp.zarr"
    res = C.collect("pick_place", 2, out, seed=3, progress=False)
    assert res["episodes"] == 2 and 0 < res["success_rate"] <= 1 and res["attempts"] >= 2
    d = C.load_dataset(out)
    ends = d["episode_ends"]
    assert ends.dtype == np.int64 and len(ends) == 2 and ends[-1] == res["steps"]
    N = int(ends[-1])
    assert d["obs"].shape == (N, 22) and d["obs"].dtype == np.float32
    assert d["action"].shape == (N, 10) and d["action"].dtype == np.float32
    assert d["goal"].shape == (N, 3) and d["ee_pos"].shape == (N, 3)
    np.testing.assert_array_equal(d["ee_pos"], d["obs"][:, :3])
    at = d["attrs"]
    assert at["task"] == "pick_place" and at["obs_dim"] == 22 and at["action_dim"] == 10
    assert at["dt"] == pytest.approx(0.1) and at["expert"] == "scripted" and at["obstacles"] is False
    assert sum(n for _, n in at["obs_keys"]) == 22
    np.testing.assert_allclose(d["goal"], C.goal_labels(d["action"], d["ee_pos"], ends))
    # Goal of the first step is where the gripper closes: at the cube.
    cube0 = d["obs"][0, 10:13]
    assert np.linalg.norm(d["goal"][0] - cube0) < 0.015
    # The same seed reproduces the dataset.
    out2 = tmp_path / "pp2.zarr"
    C.collect("pick_place", 2, out2, seed=3, progress=False)
    np.testing.assert_array_equal(C.load_dataset(out2)["action"], d["action"])
    with pytest.raises(FileExistsError):
        C.collect("pick_place", 1, out, progress=False)


def test_cli_refuses_overwrite_and_prints_json(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    assert C.main(["--task", "peg_insertion", "--episodes", "1", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    rc = C.main(["--task", "peg_insertion", "--episodes", "1", "--out", str(out), "--force", "--json", "--seed", "1"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip())
    assert set(res) == {"episodes", "success_rate", "steps"} and res["episodes"] == 1
    assert C.load_dataset(out)["attrs"]["task"] == "peg_insertion"
    with pytest.raises(SystemExit):
        C.main(["--task", "nope", "--episodes", "1", "--out", str(tmp_path / "x")])


def test_collect_images(tmp_path):
    from services.robot_sim.sim import rendering_available

    if not rendering_available():
        pytest.skip("offscreen rendering unavailable")
    out = tmp_path / "img.zarr"
    C.collect("pick_place", 1, out, images=True, cameras=("ext0",), progress=False, seed=2)
    d = C.load_dataset(out)
    assert d["img_ext0"].shape == (len(d["obs"]), 96, 96, 3) and d["img_ext0"].dtype == np.uint8
    assert "img_wrist" not in d


def test_collect_cli_records_the_cameras_at_the_size_asked(tmp_path):
    from services.robot_sim.sim import rendering_available

    if not rendering_available():
        pytest.skip("offscreen rendering unavailable")
    out = tmp_path / "img.zarr"
    args = ["--task", "pick_place", "--episodes", "1", "--seed", "2", "--out", str(out)]
    assert C.main([*args, "--images", "--cameras", "wrist", "--image-size", "32"]) == 0
    d = C.load_dataset(out)
    assert d["img_wrist"].shape == (len(d["obs"]), 32, 32, 3) and "img_ext0" not in d
    assert C.main([*args, "--force", "--images", "--cameras", "ext9"]) == 2  # unknown camera: an error
    assert C.load_dataset(out)["img_wrist"].shape[1] == 32  # refused before --force removed anything
