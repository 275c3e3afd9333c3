"""Consistency flow matching (FlowPolicy's objective) on cases with known answers."""

import torch

from bridgepolicy.consistency_fm import consistency_fm_loss, sample_euler


def test_the_exact_velocity_of_a_single_target_has_zero_loss_and_one_euler_step_reaches_it():
    x1 = torch.tensor([[0.3, -0.7], [1.2, 0.1]]).reshape(2, 1, 2)
    noise = torch.randn(2, 1, 2)
    # for a point target and the straight path x_t = t x1 + (1 - t) x0, the velocity is (x1 - x_t) / (1 - t)
    v = lambda x, t: (x1 - x) / (1 - t).clamp_min(1e-6).view(-1, 1, 1)  # noqa: E731
    for t in (0.01, 0.3, 0.495, 0.5, 0.7, 0.995):
        loss = consistency_fm_loss(v, x1, noise, torch.full((2,), t), num_segments=2)
        assert loss.item() < 1e-10, t
    assert torch.allclose(sample_euler(v, noise, nfe=1), x1, atol=1e-6)


def test_a_wrong_velocity_is_penalised_and_the_target_branch_carries_no_gradient_by_default():
    x1, noise = torch.randn(8, 4, 2), torch.randn(8, 4, 2)
    w = torch.zeros(1, requires_grad=True)
    v = lambda x, t: w * x  # noqa: E731
    t = torch.rand(8) * 0.99 + 0.01
    loss = consistency_fm_loss(v, x1, noise, t)
    assert loss.item() > 1e-6
    (g_stop,) = torch.autograd.grad(loss, w)
    loss = consistency_fm_loss(v, x1, noise, t, target_grad=True)
    (g_both,) = torch.autograd.grad(loss, w)
    assert not torch.allclose(g_stop, g_both)


def test_boundary_zero_anchors_every_sample_to_the_straight_path_which_is_segment_wise_flow_matching():
    x1, noise = torch.randn(16, 4, 2), torch.randn(16, 4, 2)
    t = torch.rand(16) * 0.99 + 0.01
    v = lambda x, t: 0.5 * x + t.view(-1, 1, 1)  # noqa: E731  (any velocity)
    end = torch.where(t <= 0.5, 0.5, 1.0).view(-1, 1, 1)
    tt = t.view(-1, 1, 1)
    fm = ((end - tt) ** 2 * (v(tt * x1 + (1 - tt) * noise, t) - (x1 - noise)) ** 2).mean()
    assert torch.allclose(consistency_fm_loss(v, x1, noise, t, boundary=0.0), fm, rtol=1e-5)
    # FlowPolicy's default (boundary 1) asks only for agreement with the network's own extrapolation: another loss
    assert not torch.allclose(consistency_fm_loss(v, x1, noise, t), fm, rtol=1e-2)
