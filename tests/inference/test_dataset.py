import json

import numpy as np
import pytest
import torch
import zarr

from services.inference.dataset import Normalizer, ReplayDataset
from services.inference.variants import TrainSpec, get_variant, make_condition

from .synth import write_synthetic_dataset

torch.set_num_threads(1)

L, E = 40, 3


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("d") / "demo.zarr", n_episodes=E, length=L, seed=0)


@pytest.fixture(scope="module")
def raw(ds_path):
    g = zarr.open_group(str(ds_path), mode="r")
    return {k: g[f"data/{k}"][:] for k in ("obs", "action", "goal", "ee_pos")}


def test_layout_attrs(ds_path):
    g = zarr.open_group(str(ds_path), mode="r")
    assert list(g["meta/episode_ends"][:]) == [40, 80, 120]
    for k in ("task", "obs_dim", "action_dim", "dt", "expert", "obstacles", "obs_keys"):
        assert k in g.attrs
    assert g["data/action"].shape == (120, 10) and g["data/obs"].dtype == np.float32


def test_window_range_and_edge_padding(ds_path, raw):
    ds = ReplayDataset(ds_path, 2, 16, 8, 4, 4)
    # DP's range for pad_before = T_o - 1, pad_after = T_a - 1: t in [0, L - T_p + T_o + T_a - 2]
    t_max = L - 16 + 2 + 8 - 2
    assert len(ds) == E * (t_max + 1)
    b = ds.get_batch(np.arange(len(ds)))
    for i in range(len(ds)):
        t = int(b["t"][i])
        s = (t // L) * L
        last = s + L - 1
        for j, k in enumerate(range(t - 1, t + 1)):
            np.testing.assert_array_equal(b["obs"][i, j], raw["obs"][max(k, s)])
        for j in range(16):
            np.testing.assert_array_equal(b["action"][i, j], raw["action"][min(t + j, last)])
        np.testing.assert_array_equal(b["goal"][i], raw["goal"][t])
    # executed actions t..t+T_a-1 are always real data
    assert np.all(b["t"] % L + 8 <= L)


def test_goal_labels_are_next_gripper_event(raw):
    act, ee, goal = raw["action"][:L], raw["ee_pos"][:L], raw["goal"][:L]
    events = [k for k in range(1, L) if act[k, 9] != act[k - 1, 9]]
    assert len(events) == 2  # close, then open
    for t in range(L):
        nxt = [e for e in events if e > t]
        np.testing.assert_allclose(goal[t], ee[nxt[0]] if nxt else ee[L - 1])


def test_normalizer_fit_and_roundtrip(ds_path, raw, tmp_path):
    ds = ReplayDataset(ds_path)
    n = ds.fit_normalizer("limits")
    a = n.normalize("action", raw["action"])
    rng = raw["action"].max(0) - raw["action"].min(0)
    varying = rng > 1e-4
    np.testing.assert_allclose(a.min(0)[varying], -1, atol=1e-5)
    np.testing.assert_allclose(a.max(0)[varying], 1, atol=1e-5)
    assert (~varying).any()  # the synthetic rotation is constant
    np.testing.assert_allclose(a[:, ~varying], 0, atol=1e-6)  # constant dims are recentred
    np.testing.assert_allclose(n.unnormalize("action", a), raw["action"], atol=1e-5)
    t = torch.tensor(raw["obs"])
    assert torch.allclose(n.unnormalize("obs", n.normalize("obs", t)), t, atol=1e-5)
    n.save(tmp_path / "n.json")
    json.loads((tmp_path / "n.json").read_text())  # plain JSON
    n2 = Normalizer.load(tmp_path / "n.json")
    np.testing.assert_array_equal(n2.normalize("goal", raw["goal"]), n.normalize("goal", raw["goal"]))


def test_normalizer_fitted_on_train_episodes_only(ds_path, raw):
    ds = ReplayDataset(ds_path, episodes=[0])
    n = ds.fit_normalizer("limits")
    a = n.normalize("action", raw["action"][:L])
    v = (raw["action"][:L].max(0) - raw["action"][:L].min(0)) > 1e-4
    np.testing.assert_allclose(a.max(0)[v], 1, atol=1e-5)
    assert set(ds.idx_start) == {0}


def test_delay_randomized_condition_slices(ds_path, raw):
    ds = ReplayDataset(ds_path, 2, 16, 8, 4, delta_max=4)
    b = ds.get_batch(np.arange(len(ds)))
    gen = torch.Generator().manual_seed(0)
    reps = 8
    src = torch.tensor(np.repeat(b["ac_src"], reps, 0))
    inside = torch.tensor(np.repeat(b["ac_src_inside"], reps, 0))
    tt = np.repeat(b["t"], reps)
    ac, valid, delta = make_condition(src, inside, get_variant("la_cfg"), TrainSpec(p_drop=0.0, delta_max=4), 4, gen)
    assert set(delta.tolist()) == {0, 1, 2, 3, 4}
    for i in range(len(tt)):
        t, d = int(tt[i]), int(delta[i])
        last = (t // L) * L + L - 1
        ok = t + d + 3 <= last
        assert bool(valid[i]) == ok
        if ok:  # A^c[k] = a_{t + delta + k}
            np.testing.assert_array_equal(ac[i].numpy(), raw["action"][t + d : t + d + 4])
        else:
            assert torch.all(ac[i] == 0)
    # aligned variants never shift
    for v in ("cfg", "sail"):
        _, _, d0 = make_condition(src, inside, get_variant(v), TrainSpec(p_drop=0.0), 4, gen)
        assert torch.all(d0 == 0)


def test_condition_drop_rate(ds_path):
    ds = ReplayDataset(ds_path, 2, 16, 8, 4, 4)
    b = ds.get_batch(np.zeros(4000, dtype=np.int64))  # t = 0: every slice is inside the episode
    gen = torch.Generator().manual_seed(1)
    ac, valid, _ = make_condition(
        torch.tensor(b["ac_src"]),
        torch.tensor(b["ac_src_inside"]),
        get_variant("la_cfg"),
        TrainSpec(p_drop=0.2),
        4,
        gen,
    )
    rate = 1 - float(valid.mean())
    assert abs(rate - 0.2) < 0.03  # ~5 sigma for n = 4000
    assert torch.all(ac[valid == 0] == 0)


def test_bad_inputs(tmp_path, ds_path):
    with pytest.raises(ValueError, match="data"):
        ReplayDataset(tmp_path / "missing.zarr")
    with pytest.raises(ValueError, match="cameras"):
        ReplayDataset(ds_path, cameras=("ext0",))
    with pytest.raises(ValueError, match="p_drop"):
        TrainSpec(p_drop=1.5)
    with pytest.raises(ValueError, match="variant"):
        get_variant("bogus")


def test_rot_identity_leaves_rot6d_unscaled_and_scales_the_rest(ds_path, raw):
    from services.inference.dataset import rotation_dims

    ds = ReplayDataset(ds_path)
    rot = rotation_dims(ds.attrs["obs_keys"])
    assert rot, "the synthetic observation has rot6d components"
    n = ds.fit_normalizer("rot_identity")
    o = n.normalize("obs", raw["obs"])
    np.testing.assert_array_equal(o[:, rot], raw["obs"][:, rot])
    a = n.normalize("action", raw["action"])
    np.testing.assert_array_equal(a[:, 3:9], raw["action"][:, 3:9])
    rest = [i for i in range(raw["obs"].shape[1]) if i not in rot]
    varying = [i for i in rest if np.ptp(raw["obs"][:, i]) > 1e-4]
    assert varying
    np.testing.assert_allclose(o[:, varying].min(0), -1, atol=1e-5)
    np.testing.assert_allclose(o[:, varying].max(0), 1, atol=1e-5)
    np.testing.assert_allclose(n.unnormalize("obs", o), raw["obs"], atol=1e-5)
    with pytest.raises(ValueError, match="norm"):
        ds.fit_normalizer("zscore")


def test_episode_selection_out_of_range_is_a_clear_error(ds_path):
    with pytest.raises(ValueError, match="no episode"):
        ReplayDataset(ds_path, episodes=[E])


def test_relative_features_append_task_positions_minus_the_hand(ds_path, raw):
    from services.inference.dataset import derive_obs

    keys = ReplayDataset(ds_path).attrs["obs_keys"]
    o = derive_obs(raw["obs"], keys, "relative")
    D = raw["obs"].shape[1]
    assert o.shape == (raw["obs"].shape[0], D + 3)  # one task position: object_pos
    np.testing.assert_array_equal(o[:, :D], raw["obs"])
    np.testing.assert_allclose(o[:, D:], raw["obs"][:, 10:13] - raw["obs"][:, 0:3], atol=1e-6)
    assert derive_obs(raw["obs"], keys, "absolute") is raw["obs"]
    ds = ReplayDataset(ds_path, obs_features="relative")
    assert ds.obs_dim == D + 3
    with pytest.raises(ValueError, match="obs_features"):
        derive_obs(raw["obs"], keys, "polar")
    with pytest.raises(ValueError, match="obs_keys describe"):
        derive_obs(raw["obs"][:, :-1], keys, "relative")


def test_pairwise_features_append_target_minus_object():
    from services.inference.dataset import derive_obs, derived_obs_keys

    keys = [("ee_pos", 3), ("ee_rot6d", 6), ("gripper", 1), ("peg_pos", 3), ("peg_rot6d", 6), ("hole_pos", 3)]
    obs = np.random.default_rng(0).normal(size=(4, 22)).astype(np.float32)
    o = derive_obs(obs, keys, "pairwise")
    names = [k for k, _ in derived_obs_keys(keys, "pairwise")]
    assert names[-3:] == ["peg_pos_rel", "hole_pos_rel", "hole_pos-peg_pos"]
    assert o.shape == (4, 22 + 9) == (4, sum(n for _, n in derived_obs_keys(keys, "pairwise")))
    np.testing.assert_array_equal(o[:, :28], derive_obs(obs, keys, "relative"))
    np.testing.assert_allclose(o[:, 28:], obs[:, 19:22] - obs[:, 10:13], atol=1e-6)


def test_near_features_resolve_millimetres_near_contact_and_saturate_far_from_it():
    from services.inference.dataset import NEAR_SCALE, derive_obs, derived_obs_keys

    keys = [("ee_pos", 3), ("ee_rot6d", 6), ("gripper", 1), ("peg_pos", 3), ("peg_rot6d", 6), ("hole_pos", 3)]
    obs = np.random.default_rng(1).normal(scale=0.2, size=(5, 22)).astype(np.float32)
    obs[0, 19:22] = obs[0, 10:13] + [0.001, -0.002, 0.0]  # the hole 1-2 mm from the peg
    o = derive_obs(obs, keys, "near")
    layout = derived_obs_keys(keys, "near")
    assert o.shape == (5, sum(n for _, n in layout)) == (5, 31 + 9)
    assert [k for k, _ in layout][-3:] == ["peg_pos_rel_near", "hole_pos_rel_near", "hole_pos-peg_pos_near"]
    np.testing.assert_array_equal(o[:, :31], derive_obs(obs, keys, "pairwise"))
    np.testing.assert_allclose(o[:, 31:], np.tanh(o[:, 22:31] / NEAR_SCALE), atol=1e-6)
    fine = o[0, 37:40]  # hole - peg, squashed: a millimetre is a tenth of the feature's range
    assert 0.09 < fine[0] < 0.11 and -0.2 < fine[1] < -0.19 and fine[2] == 0.0
    assert np.all(np.abs(o[:, 31:]) <= 1.0)


@pytest.mark.parametrize("norm", ["limits", "rot_identity"])
def test_near_features_are_left_unscaled_by_the_normalizer(ds_path, norm):
    from services.inference.dataset import derived_obs_keys, near_dims

    ds = ReplayDataset(ds_path, obs_features="near")
    dims = near_dims(derived_obs_keys(ds.attrs["obs_keys"], "near"))
    assert len(dims) == 3 and ds.obs_dim == dims[-1] + 1  # object - hand, squashed, last
    p = ds.fit_normalizer(norm).params["obs"]
    np.testing.assert_array_equal(p.scale[dims], 1.0)
    np.testing.assert_array_equal(p.offset[dims], 0.0)
    assert not np.all(p.scale[: dims[0]] == 1.0)  # the rest is still min-max scaled


def test_proprio_features_keep_the_robot_state_only(ds_path, raw):
    from services.inference.dataset import derive_obs, derived_obs_keys

    keys = ReplayDataset(ds_path).attrs["obs_keys"]
    o = derive_obs(raw["obs"], keys, "proprio")
    np.testing.assert_array_equal(o, raw["obs"][:, :10])
    np.testing.assert_array_equal(derive_obs(raw["obs"][:, :10], keys, "proprio"), o)  # a real robot's
    assert [k for k, _ in derived_obs_keys(keys, "proprio")] == ["ee_pos", "ee_rot6d", "gripper"]
    ds = ReplayDataset(ds_path, obs_features="proprio")
    assert ds.obs_dim == 10
    norm = ds.fit_normalizer("rot_identity")  # the rotation dims of the derived layout
    assert norm.params["obs"].scale.shape == (10,)
    assert norm.params["obs"].scale[3:9] == pytest.approx([1.0] * 6) and not norm.params["obs"].offset[3:9].any()
    with pytest.raises(ValueError, match="expected 10"):
        derive_obs(raw["obs"][:, :11], keys, "proprio")
    with pytest.raises(ValueError, match="must begin with"):
        derive_obs(raw["obs"], [("object_pos", 3), *keys[:3]], "proprio")


def test_ee_action_frame_takes_positions_relative_to_the_newest_hand(ds_path, raw):
    from services.inference.dataset import from_action_frame, to_action_frame

    world = ReplayDataset(ds_path, 2, 16, 8, 4, 4)
    ee = ReplayDataset(ds_path, 2, 16, 8, 4, 4, action_frame="ee")
    idx = np.arange(len(ee))
    bw, be = world.get_batch(idx), ee.get_batch(idx)
    hand = raw["obs"][bw["t"], 0:3]
    np.testing.assert_allclose(be["action"][..., :3], bw["action"][..., :3] - hand[:, None], atol=1e-6)
    np.testing.assert_allclose(be["ac_src"][..., :3], bw["ac_src"][..., :3] - hand[:, None], atol=1e-6)
    np.testing.assert_array_equal(be["action"][..., 3:], bw["action"][..., 3:])
    np.testing.assert_array_equal(be["goal"], bw["goal"])  # the goal stays in world coordinates
    np.testing.assert_allclose(from_action_frame(be["action"], hand, "ee"), bw["action"], atol=1e-6)
    assert to_action_frame(bw["action"], hand, "world") is bw["action"]
    # fitted on every relative window: the normalized chunks and conditions stay within [-1, 1]
    n = ee.fit_normalizer("rot_identity")
    b = ee.get_batch(idx, n)
    assert np.abs(b["action"]).max() <= 1.0 + 1e-5 and np.abs(b["ac_src"]).max() <= 1.0 + 1e-5
    # and they use the range: fitted on the relative windows, not on the world positions
    assert np.all(np.abs(b["action"][..., :3]).reshape(-1, 3).max(0) >= 0.99)
    with pytest.raises(ValueError, match="action_frame"):
        ReplayDataset(ds_path, 2, 16, 8, 4, 4, action_frame="tool")


def test_aux_state_keeps_the_task_positions_proprio_removes(ds_path, raw):
    from services.inference.dataset import aux_state_dims

    keys = ReplayDataset(ds_path).attrs["obs_keys"]
    dims = aux_state_dims(keys)
    assert dims and not set(dims) & set(range(10))  # task positions, never the robot's own state
    ds = ReplayDataset(ds_path, obs_features="proprio", aux_state=True)
    assert ds.obs_dim == 10 and ds.aux_dim == len(dims)
    norm = ds.fit_normalizer("rot_identity")
    b = ds.get_batch(np.arange(len(ds))[:5])
    t = b["t"]
    np.testing.assert_array_equal(b["aux"][:, -1], raw["obs"][t][:, dims])  # the newest observation step
    bn = ds.get_batch(np.arange(len(ds))[:5], norm)
    assert bn["aux"].shape == (5, ds.n_obs_steps, len(dims))
    assert np.abs(bn["aux"]).max() <= 1.0 + 1e-5  # min-max scaled on the training episodes
    assert "aux" not in ReplayDataset(ds_path, obs_features="proprio").get_batch(np.arange(2))
