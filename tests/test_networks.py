"""Shared networks: sizes of the presets, shapes, the aligner's fusion and CLIP loss."""

import math

import pytest
import torch

from bridgepolicy.networks.aligner import AlignerConfig, SemanticAligner, alignment_loss, clip_loss
from bridgepolicy.networks.encoders import ObservationEncoder, PointNetEncoder, max_over_points
from bridgepolicy.networks.unet import UNET_PRESETS, ConditionalUnet1D
from bridgepolicy.policies import make_policy


def n_params(m):
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize(
    "preset, expected",
    # measured with DP3's 256-dim condition (2 obs steps x (64 + 64)) and a 4-dim action
    [("cpu", 5_334_596), ("simple", 7_375_236), ("paper", 255_074_436)],
)
def test_unet_presets_have_the_parameter_counts_of_dp3_and_simple_dp3(preset, expected):
    unet = ConditionalUnet1D(action_dim=4, global_cond_dim=256, config=UNET_PRESETS[preset])
    assert n_params(unet) == expected
    out = unet(torch.randn(2, 8, 4), torch.tensor([3, 97]), torch.randn(2, 256))
    assert out.shape == (2, 8, 4)


def test_unet_refuses_a_horizon_it_cannot_downsample():
    unet = ConditionalUnet1D(4, 16, UNET_PRESETS["cpu"])
    with pytest.raises(ValueError, match="divisible"):
        unet(torch.randn(1, 6, 4), torch.tensor([0]), torch.randn(1, 16))


def test_observation_encoder_builds_dp3s_256_dim_condition():
    enc = ObservationEncoder(state_dim=9, point_channels=3, n_obs_steps=2)
    out = enc(torch.randn(5, 2, 512, 3), torch.randn(5, 2, 9))
    assert out.shape == (5, 256) and enc.out_dim == 256


def test_point_encoder_is_blind_to_order_and_duplicated_points():
    enc = PointNetEncoder()
    pts = torch.randn(2, 100, 3)
    base = enc(pts)
    assert torch.allclose(enc(pts[:, torch.randperm(100)]), base, atol=1e-6)
    assert torch.allclose(enc(torch.cat([pts, pts[:, :37]], dim=1)), base, atol=1e-6)


def test_pooling_before_the_last_relu_gives_the_values_and_gradients_of_pooling_after_it():
    torch.manual_seed(0)
    enc = PointNetEncoder(3, (16, 32), 8)
    points = torch.randn(6, 50, 3)
    points[0, 7] = points[0, 3]  # a point present twice ties for every channel's maximum

    def grads(pool):
        enc.zero_grad()
        pool().square().sum().backward()
        return [p.grad.clone() for p in enc.point_mlp.parameters()]

    def after_relu():
        return enc.point_mlp(points).amax(dim=-2)

    def before_relu():
        return max_over_points(enc.point_mlp, points)

    assert torch.equal(before_relu(), after_relu())
    # float32: amax, which shares a tie's gradient as pooling after the ReLU does, bit for bit
    assert all(torch.equal(a, b) for a, b in zip(grads(before_relu), grads(after_relu)))
    # a tie: float32 shares its gradient between the tied points, bf16 autocast (the fast path) gives it to one
    x = torch.tensor([[[1.0, -1.0], [3.0, -2.0], [3.0, -3.0]]], requires_grad=True)  # 3 points, 2 channels
    for autocast, expected in ((False, [[0, 0], [0.5, 0], [0.5, 0]]), (True, [[0, 0], [1, 0], [0, 0]])):
        x.grad = None
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            pooled = max_over_points(torch.nn.Sequential(torch.nn.ReLU()), x)
        assert pooled.tolist() == [[3.0, 0.0]]  # channel 2: every point negative, so no gradient
        pooled.sum().backward()
        assert x.grad[0].tolist() == expected
    with pytest.raises(TypeError, match="ends in ReLU, got Linear last"):
        max_over_points(torch.nn.Sequential(torch.nn.Linear(3, 4)), points)


@pytest.mark.parametrize("fusion", ["cross_attention", "concat"])
def test_aligner_yields_z_obs_with_the_action_chunk_shape(fusion):
    al = SemanticAligner(9, 3, n_obs_steps=2, horizon=8, action_dim=4, config=AlignerConfig(fusion=fusion))
    z = al(torch.randn(6, 2, 512, 3), torch.randn(6, 2, 9))
    assert z.shape == (6, 8, 4)
    assert n_params(al) < 1_000_000  # the paper: under 1M


def test_cross_attention_output_is_a_convex_combination_of_state_tokens():
    al = SemanticAligner(9, 3, 2, 8, 4)
    pc, st = torch.randn(3, 2, 64, 3), torch.randn(3, 2, 9)
    z = al(pc, st)
    z_s = al.state_mlp(st.reshape(3, -1)).reshape(3, al.L, 4)
    lo, hi = z_s.amin(dim=1, keepdim=True), z_s.amax(dim=1, keepdim=True)
    assert ((z >= lo - 1e-6) & (z <= hi + 1e-6)).all()


def test_unknown_fusion_is_refused():
    with pytest.raises(ValueError, match="cross_attention"):
        SemanticAligner(9, 3, 2, 8, 4, AlignerConfig(fusion="sum"))


def test_clip_loss_matches_eq8_by_hand_and_sums_both_directions():
    x = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    y = torch.tensor([[0.5, 0.5], [0.0, 1.0], [2.0, 0.0]])
    tau = 0.7
    by_hand = 0.0
    for j in range(3):
        num = math.exp(x[j] @ y[j] / tau)
        den = sum(math.exp(x[i] @ y[j] / tau) for i in range(3))
        by_hand -= math.log(num / den) / 3
    assert clip_loss(x, y, tau).item() == pytest.approx(by_hand, rel=1e-6)
    both = alignment_loss(x.reshape(3, 1, 2), y.reshape(3, 1, 2), tau).item()
    assert both == pytest.approx(by_hand + clip_loss(y, x, tau).item(), rel=1e-6)
    # aligned, well-separated pairs give a loss near 0; a batch of identical rows gives 2 ln n
    eye = 10 * torch.eye(4)
    assert alignment_loss(eye, eye, 1.0).item() < 1e-3
    assert alignment_loss(torch.ones(4, 3), torch.ones(4, 3), 1.0).item() == pytest.approx(2 * math.log(4))


def test_bridge_policy_freezes_its_aligner_after_the_configured_fraction():
    p = make_policy("bridge", freeze_aligner_at=0.25)
    p.on_train_step(24, 100)
    assert all(q.requires_grad for q in p.aligner.parameters())
    p.on_train_step(25, 100)
    assert not any(q.requires_grad for q in p.aligner.parameters())
    assert all(q.requires_grad for q in p.unet.parameters())
