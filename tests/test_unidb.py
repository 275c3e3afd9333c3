"""The bridge math held to the paper (Eqs. 2 and 5) and to the design notes' test vectors."""

import math

import pytest
import torch

from bridgepolicy import unidb
from bridgepolicy.unidb import UniDBSchedule

S = UniDBSchedule()
TEN_STEPS = S.timesteps(10)  # the paper's grid: 100, 90, ..., 10, 0


def test_cosine_theta_schedule_matches_reference_values():
    assert S.theta.shape == (101,)
    assert S.theta[0].item() == pytest.approx(6.14e-4, rel=1e-3)
    assert S.theta[50].item() == pytest.approx(0.506, abs=5e-4)
    assert S.theta[100].item() == pytest.approx(0.9998, abs=1e-4)
    assert S.theta_bar_T == pytest.approx(-math.log(0.005), rel=1e-12)  # 5.2983
    assert math.exp(-S.theta_bar_T) == pytest.approx(S.eps)


def test_lambda_is_a_standard_deviation():
    # steady variance lam^2 = 0.038447; sigma_bar_T^2 approaches it
    assert S.lam**2 == pytest.approx(0.038447, rel=1e-4)
    assert S.sigma_bar_sq(torch.tensor([100])).item() == pytest.approx(0.038447 * (1 - 0.005**2), rel=1e-4)


def test_marginal_coefficients_match_the_design_test_vector():
    t = torch.tensor([100, 90, 80, 70, 60, 50, 40, 30, 20, 10, 0])
    m_ref = [1.3e-8, 0.0122, 0.0368, 0.0909, 0.1952, 0.3608, 0.5691, 0.7713, 0.9162, 0.9854, 1.0]
    s_ref = [0.0, 0.1832, 0.1942, 0.1950, 0.1922, 0.1829, 0.1612, 0.1248, 0.0786, 0.0334, 0.0]
    m, s = S.marginal_coeffs(t)
    assert m[0].item() == pytest.approx(1.3e-8, rel=0.01)
    assert m[1:].tolist() == pytest.approx(m_ref[1:], abs=6e-5)
    assert s.tolist() == pytest.approx(s_ref, abs=6e-5)
    assert s[0].item() == 0.0 and s[-1].item() == 0.0


def test_closed_form_marginal_matches_euler_maruyama_simulation_of_eq2():
    """Simulate d a = h_t (a_T - a) dt + g_t dw (paper Eq. 2) on a grid 100x finer than the schedule."""
    torch.manual_seed(0)
    n_paths, K = 20000, 100
    a0, aT = 0.8, -0.5
    lam2, gamma, dt = S.lam**2, S.gamma, S.dt
    y = torch.full((n_paths,), a0 - aT, dtype=torch.float64)  # y = a - a_T
    tb = S.theta_bar
    checks = {10: None, 30: None, 50: None, 70: None, 90: None}
    for i in range(1, 91):  # step i covers (i - 1, i] with rate theta_i
        th = S.theta[i].item()
        g2 = 2 * lam2 * th
        for k in range(K):
            u = tb[i - 1].item() + (tb[i] - tb[i - 1]).item() * (k + 0.5) / K  # theta_bar at mid-substep
            rest = S.theta_bar_T - u
            h = th + g2 * math.exp(-2 * rest) / (1 / gamma + lam2 * -math.expm1(-2 * rest))
            y = y - h * y * (dt / K) + math.sqrt(g2 * dt / K) * torch.randn(n_paths, dtype=torch.float64)
        if i in checks:
            checks[i] = (y.mean().item() + aT, y.std().item())
    for t, (mean, std) in checks.items():
        m, s = (c.item() for c in S.marginal_coeffs(torch.tensor([t])))
        assert mean == pytest.approx(m * a0 + (1 - m) * aT, abs=4 * s / math.sqrt(n_paths) + 1e-3), t
        assert std == pytest.approx(s, rel=0.02), t


def test_one_update_with_perfect_x0_maps_marginal_at_s_onto_marginal_at_t():
    """a_s ~ N(m_s a0 + (1 - m_s) aT, s_s^2) and a_theta = a0 give a_t ~ N(m_t a0 + (1 - m_t) aT, s_t^2).

    Measured residuals (float64): means under 3e-16; variances 3.4e-7 on the first step from T (s_t^2 =
    0.0336 there) and at most 7.4e-9 on every later step of the 10-NFE grid.
    """
    a0, aT = 0.7, -0.3
    steps = S.timesteps(10)
    assert steps == [100, 90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    for s, t in zip(steps[:-1], steps[1:]):
        c_s, c_x0, c_T, delta = S.update_coeffs(s, t)
        m_s, sd_s = (c.item() for c in S.marginal_coeffs(torch.tensor([s])))
        m_t, sd_t = (c.item() for c in S.marginal_coeffs(torch.tensor([t])))
        mean = c_s * (m_s * a0 + (1 - m_s) * aT) + c_x0 * a0 + c_T * aT
        var = c_s**2 * sd_s**2 + delta**2
        assert abs(mean - (m_t * a0 + (1 - m_t) * aT)) < 1e-12
        assert abs(var - sd_t**2) < (5e-7 if s == 100 else 1e-8), (s, t)
    # and for other grids, e.g. 5 and 20 NFE
    for nfe in (5, 20):
        steps = S.timesteps(nfe)
        for s, t in zip(steps[1:-1], steps[2:]):
            c_s, c_x0, c_T, delta = S.update_coeffs(s, t)
            sd_s = S.marginal_coeffs(torch.tensor([s]))[1].item()
            sd_t = S.marginal_coeffs(torch.tensor([t]))[1].item()
            assert abs(c_s**2 * sd_s**2 + delta**2 - sd_t**2) < 1e-7


def test_update_coefficients_at_the_ends_of_the_bridge():
    c_s, c_x0, c_T, delta = S.update_coeffs(100, 90)
    assert c_s == 0.0  # kappa_T = 0: the first step does not look at a_s (= a_T anyway)
    c_s, c_x0, c_T, delta = S.update_coeffs(10, 0)
    assert (c_s, c_x0, c_T, delta) == pytest.approx((0.0, 1.0, 0.0, 0.0), abs=1e-12)  # lands on a_theta


def test_sampler_with_perfect_x0_reproduces_the_marginal_statistics():
    """Monte Carlo over the full 10-NFE chain: intermediate a_t have the bridge marginal's mean and std."""
    a0 = torch.tensor([0.5, -1.0], dtype=torch.float64)
    aT = torch.tensor([-0.2, 0.3], dtype=torch.float64).expand(40000, 2).contiguous()
    seen = {}

    def x0_fn(a_t, t):
        seen[int(t[0])] = a_t.clone()
        return a0.expand_as(a_t)

    out = unidb.sample(x0_fn, aT, TEN_STEPS, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out, a0.expand_as(out), atol=1e-12)  # last step is noise-free, lands on a0
    for t in (80, 50, 20):
        m, s = (c.item() for c in S.marginal_coeffs(torch.tensor([t])))
        x = seen[t]
        assert x.mean(0).tolist() == pytest.approx((m * a0 + (1 - m) * aT[0]).tolist(), abs=4 * s / 200 + 1e-4)
        assert x.std(0).tolist() == pytest.approx([s, s], rel=0.02)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_q_sample_and_sample_are_finite_at_both_ends_in_any_batch_shape(dtype):
    a0 = torch.randn(3, 5, 8, 4, dtype=dtype)
    aT = torch.randn(3, 5, 8, 4, dtype=dtype)
    for t in (0, 1, 99, 100):
        tt = torch.full((3,), t)
        x = unidb.q_sample(a0, aT, tt, torch.randn_like(a0))
        assert x.dtype == dtype and torch.isfinite(x).all()
    assert torch.allclose(unidb.q_sample(a0, aT, torch.zeros(3, dtype=torch.long), torch.randn_like(a0)), a0)
    xT = unidb.q_sample(a0, aT, torch.full((3,), 100), torch.randn_like(a0))
    assert (xT - aT).abs().max().item() < 1e-6
    out = unidb.sample(lambda a, t: torch.tanh(a), aT, TEN_STEPS)
    assert out.shape == aT.shape and out.dtype == dtype and torch.isfinite(out).all()


def test_sample_calls_x0_fn_with_integer_steps_and_is_seeded():
    calls = []

    def x0_fn(a, t):
        calls.append(t.clone())
        return 0.5 * a

    aT = torch.randn(4, 8, 2)
    a = unidb.sample(x0_fn, aT, TEN_STEPS, generator=torch.Generator().manual_seed(1))
    b = unidb.sample(x0_fn, aT, TEN_STEPS, generator=torch.Generator().manual_seed(1))
    c = unidb.sample(x0_fn, aT, TEN_STEPS, generator=torch.Generator().manual_seed(2))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert [int(t[0]) for t in calls[:10]] == [100, 90, 80, 70, 60, 50, 40, 30, 20, 10]
    assert calls[0].shape == (4,) and calls[0].dtype == torch.long


def test_sample_follows_any_decreasing_grid_and_reports_each_update_to_its_callback():
    aT = torch.randn(3, 8, 2)
    seen = []
    out = unidb.sample(lambda a, t: torch.zeros_like(a), aT, [100, 70, 20, 0], callback=seen.append)
    assert [(u["i"], u["s"], u["t"]) for u in seen] == [(0, 100, 70), (1, 70, 20), (2, 20, 0)]
    assert torch.equal(seen[-1]["a_t"], out)
    # with x0 = 0 the last (noise-free) update leaves c_T a_T: the coefficient of a_T from 20 to 0
    c_s, c_x0, c_T, delta = S.update_coeffs(20, 0)
    assert delta == 0.0
    torch.testing.assert_close(out, c_s * seen[1]["a_t"] + c_T * aT)
    for bad in ([90, 0], [100, 50], [100, 50, 50, 0], [100]):
        with pytest.raises(ValueError, match="decrease strictly"):
            unidb.sample(lambda a, t: a, aT, bad)


def test_bad_arguments_are_refused_with_clear_errors():
    with pytest.raises(ValueError, match="gamma"):
        UniDBSchedule(gamma=float("inf"))
    with pytest.raises(TypeError, match="integer"):
        S.marginal_coeffs(torch.tensor([0.5]))
    with pytest.raises(ValueError, match=r"\[0, T=100\]"):
        S.marginal_coeffs(torch.tensor([101]))
    with pytest.raises(ValueError, match="shape"):
        unidb.q_sample(torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(3, dtype=torch.long), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="nfe"):
        S.timesteps(0)
