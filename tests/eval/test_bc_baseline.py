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
