import json

import numpy as np
import pytest
import torch
import zarr

from lago.bench.inference import run as bench_run
from services.inference.policy import Policy
from services.inference.train import TrainConfig, main as train_main, train

from .synth import OBS_KEYS, write_synthetic_dataset

torch.set_num_threads(1)


def _cfg(data, out, **kw):
    base = dict(
        task="synthetic",
        variant="la_cfg",
        data=str(data),
        out=str(out),
        steps=8,
        batch=8,
        down_dims=(16, 32),
        step_embed_dim=16,
        goal_hidden=32,
        cond_embed_dim=16,
        ckpt_every=4,
        log_every=1,
        progress=False,
        seed=0,
    )
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_synthetic_dataset(tmp_path_factory.mktemp("d") / "demo.zarr", n_episodes=2, length=30, seed=1)


@pytest.fixture(scope="module")
def ckpt(data, tmp_path_factory):
    return train(_cfg(data, tmp_path_factory.mktemp("run") / "r"))


def test_checkpoint_files_are_safetensors_and_json(ckpt):
    names = sorted(p.name for p in ckpt.iterdir())
    assert names == [
        "config.json",
        "model.safetensors",
        "normalizer.json",
        "train_state.json",
        "train_state.safetensors",
    ]
    cfg = json.loads((ckpt / "config.json").read_text())
    assert cfg["step"] == 8 and cfg["model"]["variant"] == "la_cfg"
    assert json.loads((ckpt.parent / "latest.json").read_text())["checkpoint"] == ckpt.name


def test_checkpoint_round_trip_identical_outputs(ckpt, data):
    g = zarr.open_group(str(data), mode="r")
    obs, act = g["data/obs"][3:5], g["data/action"][4:8]
    p1 = Policy.load(ckpt, device="cpu")
    p2 = Policy.load(ckpt.parent, device="cpu")  # run dir -> latest
    for w in (1.0, 1.5):
        a1, g1 = p1.predict(obs, act, w=w, seed=7)
        a2, g2 = p2.predict(obs, act, w=w, seed=7)
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(g1, g2)
    assert a1.shape == (16, 10) and a1.dtype == np.float32 and g1.shape == (3,)
    # a different seed gives a different sample; no condition differs from a condition
    assert not np.allclose(p1.predict(obs, act, seed=8)[0], a1)
    assert not np.allclose(p1.predict(obs, None, seed=7)[0], p1.predict(obs, act, seed=7)[0])
    # batched CFG and naive CFG agree through the policy API too
    ab, _ = p1.predict(obs, act, w=2.0, seed=3, mode="batched")
    an, _ = p1.predict(obs, act, w=2.0, seed=3, mode="naive")
    np.testing.assert_allclose(ab, an, atol=1e-4)


def test_resume_continues_exactly(data, tmp_path):
    straight = train(_cfg(data, tmp_path / "a", steps=8))
    train(_cfg(data, tmp_path / "b", steps=8, stop_after=4))
    resumed = train(_cfg(data, tmp_path / "b", steps=8, resume=True))
    log_a = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    log_b = [json.loads(x) for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log_b] == list(range(1, 9))
    np.testing.assert_allclose([r["loss"] for r in log_b], [r["loss"] for r in log_a], rtol=1e-5)
    from safetensors.torch import load_file

    wa, wb = load_file(str(straight / "model.safetensors")), load_file(str(resumed / "model.safetensors"))
    for k in wa:
        assert torch.allclose(wa[k], wb[k], atol=1e-6), k


def test_predict_rejects_malformed_inputs(ckpt):
    p = Policy.load(ckpt, device="cpu")
    obs = np.zeros((2, p.obs_dim), np.float32)
    fut = np.zeros((4, 10), np.float32)
    bad = [
        (dict(obs_hist=np.zeros((3, p.obs_dim))), "obs_hist"),
        (dict(obs_hist=np.zeros((2, p.obs_dim + 1))), "obs_hist"),
        (dict(obs_hist=np.full((2, p.obs_dim), np.nan)), "obs_hist"),
        (dict(obs_hist=np.array([["a"] * p.obs_dim] * 2)), "obs_hist"),
        (dict(obs_hist=obs, future_actions=np.zeros((3, 10))), "future_actions"),
        (dict(obs_hist=obs, future_actions=np.zeros((4, 9))), "future_actions"),
        (dict(obs_hist=obs, future_actions=np.full((4, 10), np.inf)), "future_actions"),
        (dict(obs_hist=obs, future_actions=fut, w=float("nan")), "w"),
        (dict(obs_hist=obs, future_actions=fut, w="strong"), "w"),
        (dict(obs_hist=obs, images={"ext0": np.zeros((2, 96, 96, 3), np.uint8)}), "images"),
    ]
    for kw, field in bad:
        with pytest.raises(ValueError, match=field):
            p.predict(**kw)
    with pytest.raises(ValueError, match="path"):
        Policy.load(ckpt.parent / "nothing")


def test_image_policy_train_and_predict(tmp_path):
    data = write_synthetic_dataset(
        tmp_path / "img.zarr", n_episodes=1, length=20, cameras=("ext0",), image_size=32, seed=2
    )
    ck = train(_cfg(data, tmp_path / "r", steps=2, batch=2, ckpt_every=2, cameras=("ext0",), image_widths=(8, 8, 8, 8)))
    p = Policy.load(ck, device="cpu")
    assert p.cfg.image_size == (32, 32) and p.cfg.crop_size == (28, 28)  # DP's 84/96 ratio
    imgs = {"ext0": np.zeros((2, 32, 32, 3), np.uint8)}
    a, g = p.predict(np.zeros((2, p.obs_dim), np.float32), None, images=imgs, seed=0)
    assert a.shape == (16, 10) and g.shape == (3,)
    with pytest.raises(ValueError, match="images"):
        p.predict(np.zeros((2, p.obs_dim), np.float32), None, images=None)
    with pytest.raises(ValueError, match="images"):
        p.predict(np.zeros((2, p.obs_dim), np.float32), None, images={"ext0": np.zeros((2, 32, 32, 3), np.float32)})


def test_proprio_image_policy_reads_no_object_pose(tmp_path):
    # the observation a robot without an object tracker has: its own state, and images
    data = write_synthetic_dataset(
        tmp_path / "img.zarr", n_episodes=1, length=20, cameras=("ext0",), image_size=32, seed=4
    )
    with pytest.raises(ValueError, match="needs cameras"):
        _cfg(data, tmp_path / "blind", obs_features="proprio")
    cfg = _cfg(
        data,
        tmp_path / "r",
        steps=2,
        batch=2,
        ckpt_every=2,
        cameras=("ext0",),
        image_widths=(8, 8),  # a 4x4 map at 32 px: spatial softmax sees where things are
        obs_features="proprio",
    )
    ck = train(cfg)
    p = Policy.load(ck, device="cpu")
    assert p.obs_dim == 10 and p.cfg.obs_dim == 10
    full = np.random.default_rng(0).normal(size=(2, sum(n for _, n in OBS_KEYS))).astype(np.float32)
    imgs = {"ext0": np.random.default_rng(1).integers(0, 255, size=(2, 32, 32, 3), dtype=np.uint8)}
    a_full, g_full = p.predict(full, None, images=imgs, seed=0)
    a_pre, g_pre = p.predict(full[:, :10], None, images=imgs, seed=0)  # a real robot's observation
    moved = full.copy()
    moved[:, 10:] += 0.3  # the objects elsewhere: the policy cannot know it from this input
    a_mov, _ = p.predict(moved, None, images=imgs, seed=0)
    np.testing.assert_array_equal(a_full, a_pre)
    np.testing.assert_array_equal(a_full, a_mov)
    np.testing.assert_array_equal(g_full, g_pre)
    other = {"ext0": 255 - imgs["ext0"]}
    # it does see: the features, and the goal head on them, follow the images
    assert not np.array_equal(p.predict(full, None, images=other, seed=0)[1], g_full)


def test_cli_main(data, tmp_path, capsys):
    rc = train_main(
        [
            "--task",
            "synthetic",
            "--variant",
            "dp",
            "--data",
            str(data),
            "--steps",
            "2",
            "--batch",
            "4",
            "--down-dims",
            "16,32",
            "--out",
            str(tmp_path / "cli"),
            "--no-progress",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert Policy.load(out["checkpoint"], device="cpu").variant == "dp"
    rc = train_main(
        [
            "--task",
            "other_task",
            "--variant",
            "dp",
            "--data",
            str(data),
            "--steps",
            "1",
            "--out",
            str(tmp_path / "cli2"),
            "--no-progress",
        ]
    )
    assert rc == 2  # task mismatch is a clear error, not a crash


def test_bench_keys():
    res = bench_run(down_dims=(16, 32), iters=2, warmup=0)
    for k in (
        "dp_ms",
        "la_cfg_w1_ms",
        "la_cfg_batched_ms",
        "naive_cfg_ms",
        "ratio_w1",
        "ratio_batched",
        "params_m",
        "down_dims",
    ):
        assert k in res
    assert res["down_dims"] == [16, 32] and res["dp_ms"] > 0


def _chunk_errors(p, obs, act, goal, T_p, n_exec):
    L = len(act)
    pos_err, grip_ok, goal_err = [], [], []
    for t in range(0, L - T_p + 2 + n_exec - 2 + 1):
        o = obs[np.maximum(np.arange(t - 1, t + 1), 0)]
        a, gl = p.predict(o, act[t : t + 4], w=1.0, seed=t)
        ref = act[np.minimum(np.arange(t, t + T_p), L - 1)]
        pos_err.append(np.abs(a[:n_exec, :3] - ref[:n_exec, :3]).mean())
        grip_ok.append(((a[:n_exec, 9] > 0.5) == (ref[:n_exec, 9] > 0.5)).mean())
        goal_err.append(np.linalg.norm(gl - goal[t]))
    return float(np.mean(pos_err)), float(np.mean(grip_ok)), float(np.mean(goal_err))


def test_tiny_model_overfits_one_demonstration(tmp_path):
    """A small la_cfg model trained 400 steps on one 20-step demonstration.

    Checks: the denoising loss falls >= 10x; the sampled executed actions (first T_a = 8 of
    each chunk) have a mean position error < 5 cm (the motion spans ~30 cm) and under half
    of an untrained network's; the gripper state is right on >= 70 % of executed steps; the goal
    is within 1 cm. At this budget the samples are still blurry (a few cm), which is why the
    action tolerance is loose; the goal head converges much faster.
    """
    from services.inference.model import PolicyNet

    data = write_synthetic_dataset(tmp_path / "one.zarr", n_episodes=1, length=20, seed=3)
    # min-max normalization, as when the tolerances below were set: the synthetic rotation is
    # constant, so rot_identity would leave the model an exact +-1 target at the clip boundary
    ck = train(
        _cfg(
            data,
            tmp_path / "of",
            steps=400,
            batch=32,
            lr=1e-3,
            down_dims=(64, 128),
            step_embed_dim=32,
            goal_hidden=64,
            cond_embed_dim=32,
            warmup=30,
            ckpt_every=400,
            norm="limits",
        )
    )
    log = [json.loads(x)["l_dp"] for x in (tmp_path / "of" / "log.jsonl").read_text().splitlines()]
    assert np.mean(log[:10]) > 10 * np.mean(log[-20:]), (np.mean(log[:10]), np.mean(log[-20:]))
    g = zarr.open_group(str(data), mode="r")
    obs, act, goal = g["data/obs"][:], g["data/action"][:], g["data/goal"][:]
    p = Policy.load(ck, device="cpu")
    pos, grip, gerr = _chunk_errors(p, obs, act, goal, 16, 8)
    torch.manual_seed(0)
    untrained = Policy(PolicyNet(p.cfg), p.normalizer, device="cpu")
    pos0, _, _ = _chunk_errors(untrained, obs, act, goal, 16, 8)
    print(f"overfit: pos {pos:.4f} (untrained {pos0:.4f}) grip {grip:.2f} goal {gerr:.4f}")
    assert pos < 0.05 and pos < pos0 / 2, (pos, pos0)
    assert grip >= 0.7, grip
    assert gerr < 0.01, gerr


def test_relative_features_and_rot_identity_checkpoint_takes_the_robots_observation(data, tmp_path):
    """A checkpoint trained on derived features still takes the observation the robot sends: the
    features and the normalization mode travel in the checkpoint."""
    ck = train(_cfg(data, tmp_path / "rel", obs_features="relative", norm="rot_identity"))
    p = Policy.load(ck, device="cpu")
    g = zarr.open_group(str(data), mode="r")
    raw = g["data/obs"][3:5]
    assert p.obs_dim == raw.shape[1] and p.cfg.obs_dim == raw.shape[1] + 3
    a, goal = p.predict(raw, None, seed=0)
    assert a.shape == (16, 10) and np.all(np.isfinite(a))
    with pytest.raises(ValueError, match="obs_hist"):
        p.predict(np.zeros((2, raw.shape[1] + 3), np.float32), None)
    n = json.loads((ck / "normalizer.json").read_text())
    assert n["action"]["scale"][3:9] == [1.0] * 6 and n["action"]["offset"][3:9] == [0.0] * 6


def test_ee_action_frame_checkpoint_answers_in_world_coordinates(data, tmp_path):
    """A checkpoint trained with ``action_frame="ee"`` takes and returns world-frame actions: the
    frame travels in the checkpoint, the condition is moved into it and the answer out of it,
    about the newest observation's hand."""
    import dataclasses

    ck = train(_cfg(data, tmp_path / "ee", action_frame="ee", norm="rot_identity"))
    p = Policy.load(ck, device="cpu")
    assert p.cfg.action_frame == "ee"
    g = zarr.open_group(str(data), mode="r")
    obs, act = g["data/obs"][3:5], g["data/action"][4:8]
    hand = obs[-1, 0:3]
    a, goal = p.predict(obs, act, seed=0)
    # the same network read in the world frame, given the condition moved by hand
    w = Policy.load(ck, device="cpu")
    w.cfg = dataclasses.replace(w.cfg, action_frame="world")
    rel = act.copy()
    rel[:, :3] -= hand
    b, goal_b = w.predict(obs, rel, seed=0)
    np.testing.assert_allclose(a[:, :3], b[:, :3] + hand, atol=1e-5)
    np.testing.assert_allclose(a[:, 3:], b[:, 3:], atol=1e-6)
    np.testing.assert_allclose(goal, goal_b, atol=1e-6)
    with pytest.raises(ValueError, match="action_frame"):
        train(_cfg(data, tmp_path / "ee", action_frame="world", resume=True))


def test_aux_state_head_trains_the_encoder_and_leaves_sampling_alone(tmp_path):
    from services.inference.diffusion import DDPMSchedule
    from services.inference.variants import TrainSpec, compute_loss

    data = write_synthetic_dataset(
        tmp_path / "img.zarr", n_episodes=1, length=20, cameras=("ext0",), image_size=32, seed=5
    )
    with pytest.raises(ValueError, match="needs --cameras"):
        _cfg(data, tmp_path / "x", aux_state=True)
    kw = dict(steps=2, batch=2, ckpt_every=2, cameras=("ext0",), image_widths=(8, 8), obs_features="proprio")
    ck = train(_cfg(data, tmp_path / "r", aux_state=True, **kw))
    log = [json.loads(x) for x in (tmp_path / "r" / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["l_aux"]) for r in log)
    p = Policy.load(ck, device="cpu")
    assert p.cfg.aux_dim > 0 and p.obs_dim == 10  # the input is still the robot's own state
    imgs = {"ext0": np.random.default_rng(1).integers(0, 255, size=(2, 32, 32, 3), dtype=np.uint8)}
    a, _ = p.predict(np.zeros((2, 10), np.float32), None, images=imgs, seed=0)
    assert np.isfinite(a).all()
    # the auxiliary loss reaches the image encoder, and a zero weight removes it from the loss
    from services.inference.dataset import ReplayDataset

    ds = ReplayDataset(data, cameras=("ext0",), obs_features="proprio", aux_state=True)
    norm = ds.fit_normalizer("rot_identity")
    batch = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in ds.get_batch(np.arange(4), norm).items()}
    net = p.net.train()
    for lam in (1.0, 0.0):
        net.zero_grad()
        g = torch.Generator().manual_seed(0)
        loss, info = compute_loss(net, DDPMSchedule(), batch, TrainSpec(lambda_aux=lam), g)
        aux = net.aux_head(net.obs_features(batch["obs"], {"ext0": batch["img_ext0"]}))
        aux_loss = torch.nn.functional.mse_loss(aux, batch["aux"])
        aux_loss.backward()
        assert any(q.grad is not None and q.grad.abs().sum() > 0 for q in net.cams["ext0"].parameters())
        expect = info["l_dp"] + 0.1 * info["l_goal"] + lam * info["l_aux"]
        assert info["loss"] == pytest.approx(expect, rel=1e-5)
    # resuming with another aux setting is refused
    with pytest.raises(ValueError, match="aux_state"):
        train(_cfg(data, tmp_path / "r", resume=True, **{**kw, "steps": 4}))
