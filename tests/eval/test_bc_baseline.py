"""The deterministic chunk-regressor baseline: it learns on the policies' windows and predicts
chunks through the Policy interface that the closed-loop check uses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lago.eval.bc_baseline import RegressorConfig, train_regressor
from tests.inference.synth import write_synthetic_dataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("bc") / "d.zarr", n_episodes=3, length=40, seed=0)


@pytest.mark.parametrize("norm", ["limits", "rot_identity"])
def test_regressor_fits_its_windows_and_predicts_unnormalized_chunks(data, norm):
    cfg = RegressorConfig(steps=300, batch=32, hidden=64, depth=2, lr=3e-3, norm=norm)
    policy, stats = train_regressor(str(data), cfg)
    assert stats["final_loss"] < 0.2 * stats["first_loss"]
    import zarr

    g = zarr.open_group(str(data), mode="r")
    obs, act = np.asarray(g["data/obs"]), np.asarray(g["data/action"])
    a, goal = policy.predict(obs[4:6])
    assert a.shape == (cfg.horizon, act.shape[1]) and goal.shape == (3,)
    # unnormalized: in the data's own units, near the demonstrated chunk
    assert np.abs(a[:8, :3] - act[5:13, :3]).mean() < 0.5 * np.abs(act[:, :3]).max()
    with pytest.raises(ValueError, match="obs_hist"):
        policy.predict(np.full((2, obs.shape[1]), np.nan))


def test_training_on_selected_episodes_only(data):
    _, stats = train_regressor(str(data), RegressorConfig(steps=2, batch=4, hidden=16, depth=1), episodes=[0])
    assert stats["episodes"] == 1


def test_closed_loop_check_runs_a_relative_feature_regressor():
    """The closed-loop check reports the observation range in the features the policy sees."""
    import subprocess
    import sys
    import tempfile

    from lago.eval.policy_check import closed_loop
    from tests.conftest import ROOT

    with tempfile.TemporaryDirectory() as d:
        subprocess.run(
            [
                sys.executable,
                "-m",
                "lago.cli",
                "collect",
                "--task",
                "pick_place",
                "--episodes",
                "1",
                "--out",
                f"{d}/pp",
            ],
            cwd=ROOT,
            check=True,
            capture_output=True,
            timeout=120,
        )
        policy, _ = train_regressor(
            f"{d}/pp",
            RegressorConfig(steps=20, batch=16, hidden=32, depth=1, norm="rot_identity", obs_features="relative"),
        )
        out = closed_loop(policy, "pick_place", 1, seed=5000)
    assert out["episodes"] == 1 and "cube_pos_rel" in out["obs_max_abs_norm"]
