import pytest
import torch
import torch.nn.functional as F

from services.inference.model import GemmConv1d, ModelConfig, PolicyNet, count_params

torch.set_num_threads(1)

VARIANTS = ["dp", "sail", "cfg", "la_cfg"]


def tiny_cfg(variant, **kw):
    base = dict(
        variant=variant,
        obs_dim=7,
        action_dim=10,
        down_dims=(16, 32),
        step_embed_dim=16,
        goal_hidden=32,
        cond_embed_dim=16,
    )
    base.update(kw)
    return ModelConfig(**base)


@pytest.mark.parametrize("variant", VARIANTS)
def test_lowdim_output_shapes(variant):
    torch.manual_seed(0)
    net = PolicyNet(tiny_cfg(variant))
    B = 3
    obs = torch.randn(B, 2, 7)
    ac = torch.randn(B, 4, 10)
    eps, goal = net(torch.randn(B, 16, 10), torch.tensor([0, 5, 99]), obs, ac, torch.tensor([1.0, 0.0, 1.0]))
    assert eps.shape == (B, 16, 10)
    assert goal.shape == (B, 3)
    assert torch.isfinite(eps).all() and torch.isfinite(goal).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_image_output_shapes(variant):
    torch.manual_seed(0)
    cfg = tiny_cfg(
        variant,
        cameras=("ext0", "wrist"),
        image_size=(32, 32),
        crop_size=(28, 28),
        image_widths=(8, 8, 8, 8),
        image_keypoints=4,
        image_feature_dim=8,
    )
    net = PolicyNet(cfg).eval()
    imgs = {c: torch.randint(0, 256, (1, 2, 32, 32, 3), dtype=torch.uint8) for c in cfg.cameras}
    eps, goal = net(torch.randn(1, 16, 10), torch.tensor([3]), torch.randn(1, 2, 7), torch.randn(1, 4, 10), None, imgs)
    assert eps.shape == (1, 16, 10) and goal.shape == (1, 3)
    with pytest.raises(ValueError, match="images"):
        net(torch.randn(1, 16, 10), torch.tensor([3]), torch.randn(1, 2, 7), None, None, None)


def test_global_cond_dims_per_variant():
    d = {v: PolicyNet(tiny_cfg(v)).global_cond_dim for v in VARIANTS}
    assert d["dp"] == 2 * 7
    assert d["sail"] == 2 * (7 + 4 * 10 + 1)  # A^c (+flag) replicated into each of T_o steps
    assert d["cfg"] == d["la_cfg"] == 2 * 7 + 16  # embedded once


def test_default_size_matches_design():
    n = count_params(PolicyNet(ModelConfig(variant="dp", obs_dim=20)))
    assert 4.5e6 < n < 5.1e6


@pytest.mark.parametrize("variant", ["sail", "cfg", "la_cfg"])
def test_absent_condition_differs_from_zero_action(variant):
    torch.manual_seed(0)
    net = PolicyNet(tiny_cfg(variant))
    feat = net.obs_features(torch.randn(2, 2, 7))
    zero = net.encode(feat, torch.zeros(2, 4, 10), torch.ones(2))
    absent = net.encode(feat, None)
    flagged = net.encode(feat, torch.randn(2, 4, 10), torch.zeros(2))
    assert not torch.allclose(zero, absent)
    # an entry flagged absent never leaks its values
    assert torch.allclose(flagged, absent)


def test_gemm_conv_matches_native():
    torch.manual_seed(0)
    for c_in, c_out, T, B in [(10, 16, 16, 1), (32, 16, 8, 2), (16, 16, 4, 3)]:
        conv = GemmConv1d(c_in, c_out, 5, padding=2)
        x = torch.randn(B, c_in, T)
        ref = F.conv1d(x, conv.weight, conv.bias, padding=2)
        assert torch.allclose(conv(x), ref, atol=1e-5)


def test_gemm_conv_gradients_match_native_at_training_batch():
    torch.manual_seed(0)
    conv = GemmConv1d(32, 64, 5, padding=2)
    x = torch.randn(64, 32, 16, requires_grad=True)
    conv(x).square().sum().backward()
    gw, gx = conv.weight.grad.clone(), x.grad.clone()
    conv.weight.grad = None
    x.grad = None
    F.conv1d(x, conv.weight, conv.bias, padding=2).square().sum().backward()
    assert torch.allclose(gw, conv.weight.grad, rtol=1e-4, atol=1e-3)
    assert torch.allclose(gx, x.grad, rtol=1e-4, atol=1e-4)


def test_split_film_equals_single_linear_on_concat():
    """DP's FiLM is Linear(Mish([s, g])); the split form must be the same function."""
    torch.manual_seed(0)
    net = PolicyNet(tiny_cfg("la_cfg"))
    blk = net.unet.mid[0]
    s, g = torch.randn(2, 16), torch.randn(2, net.global_cond_dim)
    W = torch.cat([blk.film_step.weight, blk.film_global.weight], dim=1)
    ref = F.linear(F.mish(torch.cat([s, g], -1)), W, blk.film_step.bias)
    got = blk.film_step(F.mish(s)) + blk.film_global(F.mish(g))
    assert torch.allclose(got, ref, atol=1e-5)


def test_prepared_global_equals_direct():
    torch.manual_seed(0)
    net = PolicyNet(tiny_cfg("cfg")).eval()
    g = torch.randn(2, net.global_cond_dim)
    x = torch.randn(2, 16, 10)
    a = net.unet(x, 7, g)
    b = net.unet(x, 7, prepared=net.unet.prepare_global(g))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def test_goal_head_reads_bottleneck_pool():
    """The goal only depends on the mid-block output averaged over the horizon."""
    torch.manual_seed(0)
    net = PolicyNet(tiny_cfg("dp")).eval()
    captured = {}
    net.unet.mid[1].register_forward_hook(lambda m, i, o: captured.setdefault("h", o))
    _, goal = net(torch.randn(1, 16, 10), torch.tensor([4]), torch.randn(1, 2, 7))
    h = captured["h"]
    assert h.shape[-1] == 16 // 2  # two levels -> one downsample
    assert torch.allclose(net.unet.goal_head(h.mean(-1)), goal)


def test_bad_config():
    with pytest.raises(ValueError, match="variant"):
        ModelConfig(variant="nope")
    with pytest.raises(ValueError, match="horizon"):
        ModelConfig(horizon=10, down_dims=(16, 32, 64))
