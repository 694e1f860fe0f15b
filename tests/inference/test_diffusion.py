import math

import numpy as np
import pytest
import torch

from services.inference.diffusion import DDIMSampler, DDPMSchedule, cosine_betas, sample_actions
from services.inference.model import ModelConfig, PolicyNet

torch.set_num_threads(1)


def test_cosine_schedule():
    s = DDPMSchedule(100)
    assert s.betas.shape == (100,)
    assert np.all(s.betas > 0) and np.all(s.betas <= 0.999)
    assert np.all(np.diff(s.alphas_cumprod) < 0)

    def abar(u):
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    # uncapped steps reproduce alpha_bar(t) / alpha_bar(0) (Nichol & Dhariwal eq. 17)
    for i in (0, 10, 50, 90):
        assert s.alphas_cumprod[i] == pytest.approx(abar((i + 1) / 100) / abar(0), rel=1e-9)
    assert cosine_betas(100)[-1] == pytest.approx(0.999)  # the cap binds at the end


def test_add_noise():
    s = DDPMSchedule(100)
    x0, eps = torch.randn(3, 16, 10), torch.randn(3, 16, 10)
    t = torch.tensor([0, 40, 99])
    xt = s.add_noise(x0, eps, t)
    for b in range(3):
        ab = s.alphas_cumprod[t[b]]
        assert torch.allclose(xt[b], math.sqrt(ab) * x0[b] + math.sqrt(1 - ab) * eps[b], atol=1e-6)


def test_leading_timesteps():
    sam = DDIMSampler(DDPMSchedule(100), 8)
    assert sam.timesteps == [84, 72, 60, 48, 36, 24, 12, 0]


def _ddim_eq12(x, eps, a_t, a_prev, sigma=0.0):
    """Song et al. (2021) eq. 12 written out directly, float64 numpy."""
    pred_x0 = (x - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)
    direction = np.sqrt(1 - a_prev - sigma**2) * eps
    return np.sqrt(a_prev) * pred_x0 + direction


def test_ddim_step_matches_equation_12():
    sched = DDPMSchedule(100)
    sam = DDIMSampler(sched, 8, clip_sample=False)
    rng = np.random.default_rng(0)
    ac = sched.alphas_cumprod
    for i, t in enumerate(sam.timesteps):
        x = rng.normal(size=(2, 16, 10))
        eps = rng.normal(size=(2, 16, 10))
        a_prev = ac[t - 12] if t - 12 >= 0 else 1.0
        ref = _ddim_eq12(x, eps, ac[t], a_prev)
        got = sam.step(torch.tensor(x, dtype=torch.float32), torch.tensor(eps, dtype=torch.float32), i)
        np.testing.assert_allclose(got.numpy(), ref, rtol=1e-4, atol=1e-4)


def test_ddim_full_loop_matches_equations_and_clip():
    """8 steps with a fixed eps-model, vs the equations with the x0 clip applied explicitly."""
    sched = DDPMSchedule(100)
    sam = DDIMSampler(sched, 8, clip_sample=True)
    ac = sched.alphas_cumprod
    rng = np.random.default_rng(1)
    x_ref = rng.normal(size=(1, 16, 10)) * 2.0
    x = torch.tensor(x_ref, dtype=torch.float32)
    for i, t in enumerate(sam.timesteps):
        eps_ref = np.tanh(x_ref) * 0.5
        a_t, a_prev = ac[t], (ac[t - 12] if t >= 12 else 1.0)
        x0 = np.clip((x_ref - np.sqrt(1 - a_t) * eps_ref) / np.sqrt(a_t), -1, 1)
        x_ref = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps_ref
        x = sam.step(x, torch.tanh(x) * 0.5, i)
    np.testing.assert_allclose(x.numpy(), x_ref, atol=1e-4)
    assert np.abs(x_ref).max() <= 1.0 + 1e-9  # last step returns the clipped x0 (alpha_prev = 1)


def test_sampler_bad_steps():
    with pytest.raises(ValueError, match="num_steps"):
        DDIMSampler(DDPMSchedule(100), 0)


@pytest.fixture(scope="module")
def cfg_net():
    torch.manual_seed(0)
    net = PolicyNet(
        ModelConfig(
            variant="la_cfg", obs_dim=7, down_dims=(16, 32), step_embed_dim=16, goal_hidden=32, cond_embed_dim=16
        )
    ).eval()
    feat = net.obs_features(torch.randn(2, 2, 7))
    with torch.inference_mode():
        cond = net.encode(feat, torch.randn(2, 4, 10), torch.ones(2))
        uncond = net.encode(feat, None)
    return net, cond, uncond


@torch.inference_mode()
def test_cfg_w0_is_unconditional_and_w1_conditional(cfg_net):
    net, cond, uncond = cfg_net
    sam = DDIMSampler(DDPMSchedule(100), 8)
    noise = torch.randn(2, 16, 10, generator=torch.Generator().manual_seed(3))
    x_u, g_u = sample_actions(net.unet, sam, noise, uncond, None, 1.0)
    x_c, g_c = sample_actions(net.unet, sam, noise, cond, None, 1.0)
    assert not torch.allclose(x_u, x_c, atol=1e-3)  # the condition matters
    for mode in ("batched", "naive"):
        x0, g0 = sample_actions(net.unet, sam, noise, cond, uncond, 0.0, mode)
        assert torch.allclose(x0, x_u, atol=1e-5) and torch.allclose(g0, g_u, atol=1e-5)
        x1, g1 = sample_actions(net.unet, sam, noise, cond, uncond, 1.0, mode)
        assert torch.allclose(x1, x_c, atol=1e-6) and torch.allclose(g1, g_c, atol=1e-6)


@torch.inference_mode()
def test_cfg_batched_equals_naive(cfg_net):
    net, cond, uncond = cfg_net
    sam = DDIMSampler(DDPMSchedule(100), 8)
    noise = torch.randn(2, 16, 10, generator=torch.Generator().manual_seed(4))
    xb, gb = sample_actions(net.unet, sam, noise, cond, uncond, 1.5, "batched")
    xn, gn = sample_actions(net.unet, sam, noise, cond, uncond, 1.5, "naive")
    assert torch.allclose(xb, xn, atol=1e-5) and torch.allclose(gb, gn, atol=1e-5)
    # and the guided result is neither of the two single predictions
    xc, _ = sample_actions(net.unet, sam, noise, cond, None, 1.0)
    assert not torch.allclose(xb, xc, atol=1e-4)


@torch.inference_mode()
def test_sample_actions_bad_args(cfg_net):
    net, cond, uncond = cfg_net
    sam = DDIMSampler(DDPMSchedule(100), 8)
    x = torch.randn(2, 16, 10)
    with pytest.raises(ValueError, match="mode"):
        sample_actions(net.unet, sam, x, cond, uncond, 1.5, "other")
    with pytest.raises(ValueError, match="w"):
        sample_actions(net.unet, sam, x, cond, uncond, float("nan"))
