"""UniDB bridge math for BridgePolicy (paper Section 3.1), as plain tensor functions.

The forward bridge is the optimally controlled GOU process of paper Eq. 2, from a_0 (the action chunk)
to a_T (the observation embedding z_obs). Its marginal is Gaussian with closed-form coefficients
(``marginal_coeffs``); the reverse process is sampled with the UniDB++ data-prediction update of paper
Eq. 5 (``update_coeffs``, ``step``, ``sample``; the notation table of ``update_coeffs`` maps each name to the
paper's symbol).

Conventions (fixed in the project's design notes, since the paper leaves them implicit):

* ``T`` integer steps; theta follows the discrete "cosine" schedule; the integrated schedule is scaled
  so that ``exp(-theta_bar_T) = eps``.
* ``lam`` is a standard deviation: the steady variance is ``lam**2`` and ``g_t**2 = 2 lam**2 theta_t``.
* ``gamma`` is the terminal penalty of the SOC problem (paper Eq. 1); keep it finite.

All coefficients are computed in float64 from a float64 table and only then cast to the dtype of the
tensors they multiply, so float32 callers get the same numbers rounded once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import torch

Tensor = torch.Tensor


def cosine_theta_schedule(T: int, s: float = 0.008) -> Tensor:
    """theta_i for i = 0..T (T + 1 values), the discrete cosine schedule of IR-SDE / UniDB.

    With n = T + 2, f(k) = cos^2(((k / n) + s) / (1 + s) * pi / 2) and abar_k = f(k) / f(0),
    theta_i = 1 - abar_{i + 1}.
    """
    n = T + 2
    k = torch.arange(n, dtype=torch.float64)
    f = torch.cos(((k / n) + s) / (1 + s) * math.pi / 2) ** 2
    abar = f / f[0]
    return 1.0 - abar[1 : T + 2]


@dataclass(frozen=True)
class UniDBSchedule:
    """The UniDB noise schedule over integer time steps t = 0..T.

    Holds float64 tables of theta_t, theta_bar_t and the derived sigma_bar quantities. ``lam`` is the
    standard deviation of the steady state (paper: lambda = 50/255), ``gamma`` the terminal penalty,
    ``eps`` the value of exp(-theta_bar_T).
    """

    T: int = 100
    lam: float = 50 / 255
    gamma: float = 1e7
    eps: float = 0.005
    theta: Tensor = field(init=False, repr=False)
    theta_bar: Tensor = field(init=False, repr=False)
    dt: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.T < 1:
            raise ValueError(f"UniDBSchedule: T must be a positive integer, got {self.T}")
        if not (0.0 < self.eps < 1.0):
            raise ValueError(f"UniDBSchedule: eps must lie in (0, 1), got {self.eps}")
        if not (self.lam > 0 and math.isfinite(self.lam)):
            raise ValueError(f"UniDBSchedule: lam must be a positive finite std, got {self.lam}")
        if not (self.gamma > 0 and math.isfinite(self.gamma)):
            raise ValueError(
                f"UniDBSchedule: gamma must be positive and finite (gamma = inf makes several "
                f"coefficients 0/0), got {self.gamma}"
            )
        theta = cosine_theta_schedule(self.T)
        cum = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(theta[1:], 0)])
        dt = -math.log(self.eps) / cum[-1].item()
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "theta_bar", dt * cum)
        object.__setattr__(self, "dt", dt)

    # -- float64 tables, indexed by integer t --------------------------------------------------
    @property
    def theta_bar_T(self) -> float:
        return self.theta_bar[-1].item()

    def sigma_bar_sq(self, t: Tensor) -> Tensor:
        """sigma_bar_t^2 = lam^2 (1 - exp(-2 theta_bar_t))."""
        return self.lam**2 * -torch.expm1(-2 * self._tb(t))

    def sigma_bar_tT_sq(self, t: Tensor) -> Tensor:
        """sigma_bar_{t:T}^2 = lam^2 (1 - exp(-2 theta_bar_{t:T}))."""
        return self.lam**2 * -torch.expm1(-2 * (self.theta_bar_T - self._tb(t)))

    def _tb(self, t: Tensor) -> Tensor:
        t = _check_steps(t, self.T)
        return self.theta_bar[t.cpu()]

    def marginal_coeffs(self, t: Tensor) -> tuple[Tensor, Tensor]:
        """(m_t, s_t) of the forward marginal a_t = m_t a_0 + (1 - m_t) a_T + s_t * noise (paper Eq. 2).

        m_t = exp(-theta_bar_t) (1 + gamma sigma_bar_{t:T}^2) / (1 + gamma sigma_bar_T^2) is the exact
        mean coefficient of Eq. 2's linear SDE for finite gamma. s_t = sigma_bar_t sigma_bar_{t:T} /
        sigma_bar_T is UniDB's std (its gamma -> inf limit, so s_0 = s_T = 0 and the sampler starts
        exactly at a_T); at gamma = 1e7 it differs from the finite-gamma std by under 1e-3 relative
        except in the last step before T. Returns float64 tensors of the shape of ``t``.
        """
        t = _check_steps(t, self.T)
        tb = self.theta_bar[t.cpu()]
        sig_T_sq = self.lam**2 * -math.expm1(-2 * self.theta_bar_T)
        sig_t_sq = self.sigma_bar_sq(t)
        sig_tT_sq = self.sigma_bar_tT_sq(t)
        m = torch.exp(-tb) * (1 + self.gamma * sig_tT_sq) / (1 + self.gamma * sig_T_sq)
        s = torch.sqrt(sig_t_sq * sig_tT_sq / sig_T_sq)
        return m.to(t.device), s.to(t.device)

    def update_coeffs(self, s: int, t: int) -> tuple[float, float, float, float]:
        """Coefficients of the UniDB++ data-prediction update from step s to t < s (paper Eq. 5, LaTeX label
        ``unidb_plus_updating_rule``). Returns (c_s, c_x0, c_T, delta) such that

            a_t = c_s a_s + c_x0 a_theta(a_s, a_T, s) + c_T a_T + delta * noise.

        Notation (our name: paper symbol: formula), with tb_u = theta_bar_u and tb_{u:T} = tb_T - tb_u:

            rho(u)          rho_u             e^{tb_u} (1 - e^{-2 tb_u})
            kappa(u)        kappa_u           e^{tb_{u:T}} (1 - e^{-2 tb_{u:T}})
            kappa_gamma(u)  kappa_{u,gamma}   e^{tb_{u:T}} ((gamma lam^2)^-1 + 1 - e^{-2 tb_{u:T}})
            c_1             c_1               (gamma lam^2)^-1 e^{2 tb_T}
            c_2             c_2               e^{2 tb_T} - 1
            D_, E_, F_      D, E, F           2 c_1 c_2 / (c_1 + c_2)^3, c_2^2 / (c_1 + c_2)^2, c_1^2 / (c_1 + c_2)^2
            c_s             coef. of a_s      kappa_{t,gamma} kappa_s rho_t / (kappa_{s,gamma} kappa_t rho_s)
            c_x0            coef. of a_theta  kappa_{t,gamma} / kappa_{0,gamma} - kappa_{t,gamma} rho_t kappa_s / (kappa_{0,gamma} kappa_t rho_s)
            c_T             coef. of a_T      1 - c_s - c_x0
            delta           delta^d_{s:t}     sqrt(lam^2 kappa_{t,gamma}^2 rho_t^2 / kappa_t^2 * [bracket]), the
                                              bracket E (e^{2 tb_s} - e^{2 tb_t}) / ((e^{2 tb_t} - 1)(e^{2 tb_s} - 1))
                                              + D log(kappa_{s,gamma} rho_t / (kappa_{t,gamma} rho_s))
                                              - F (e^{-tb_T - tb_t} / kappa_{t,gamma} - e^{-tb_T - tb_s} / kappa_{s,gamma})
        """
        if not (0 <= t < s <= self.T):
            raise ValueError(f"update_coeffs: need 0 <= t < s <= T={self.T}, got s={s}, t={t}")
        tb = self.theta_bar.tolist()
        tb_T = tb[-1]
        lam2, gamma = self.lam**2, self.gamma

        def rho(u: int) -> float:
            return math.exp(tb[u]) * -math.expm1(-2 * tb[u])

        def kappa(u: int) -> float:
            return math.exp(tb_T - tb[u]) * -math.expm1(-2 * (tb_T - tb[u]))

        def kappa_gamma(u: int) -> float:
            return math.exp(tb_T - tb[u]) * (1 / (gamma * lam2) - math.expm1(-2 * (tb_T - tb[u])))

        c_s = kappa_gamma(t) * kappa(s) * rho(t) / (kappa_gamma(s) * kappa(t) * rho(s))
        c_x0 = kappa_gamma(t) / kappa_gamma(0) - kappa_gamma(t) * rho(t) * kappa(s) / (kappa_gamma(0) * kappa(t) * rho(s))
        c_T = 1.0 - c_s - c_x0
        if t == 0:
            # rho_0 = 0 and e^{2 tb_0} - 1 = 0: the noise term is 0 * inf; the last step is deterministic
            # (paper Algorithm 2).
            return c_s, c_x0, c_T, 0.0
        c_1 = math.exp(2 * tb_T) / (gamma * lam2)
        c_2 = math.expm1(2 * tb_T)
        D_ = 2 * c_1 * c_2 / (c_1 + c_2) ** 3
        E_ = c_2**2 / (c_1 + c_2) ** 2
        F_ = c_1**2 / (c_1 + c_2) ** 2
        bracket = (
            E_ * (math.exp(2 * tb[s]) - math.exp(2 * tb[t])) / (math.expm1(2 * tb[t]) * math.expm1(2 * tb[s]))
            + D_ * math.log(kappa_gamma(s) * rho(t) / (kappa_gamma(t) * rho(s)))
            - F_ * (math.exp(-tb_T - tb[t]) / kappa_gamma(t) - math.exp(-tb_T - tb[s]) / kappa_gamma(s))
        )
        delta_sq = lam2 * kappa_gamma(t) ** 2 * rho(t) ** 2 / kappa(t) ** 2 * bracket
        return c_s, c_x0, c_T, math.sqrt(max(delta_sq, 0.0))

    def timesteps(self, nfe: int) -> list[int]:
        """The time grid of an nfe-step sampler: nfe + 1 integer steps T = t_0 > t_1 > ... > t_nfe = 0,
        evenly spaced (10 NFE: 100, 90, ..., 10, 0)."""
        if not (1 <= nfe <= self.T):
            raise ValueError(f"nfe must lie in [1, T={self.T}], got {nfe}")
        steps = torch.linspace(self.T, 0, nfe + 1, dtype=torch.float64).round().long().tolist()
        return steps


DEFAULT_SCHEDULE = UniDBSchedule()


def _check_steps(t: Tensor, T: int) -> Tensor:
    if not isinstance(t, Tensor) or t.dtype.is_floating_point or t.dtype == torch.bool:
        raise TypeError(f"time steps must be an integer tensor, got {type(t).__name__} {getattr(t, 'dtype', '')}")
    if t.numel() and (t.min() < 0 or t.max() > T):
        raise ValueError(f"time steps must lie in [0, T={T}], got range [{t.min().item()}, {t.max().item()}]")
    return t.long()


def _per_sample(c: Tensor, like: Tensor) -> Tensor:
    """Reshape per-sample coefficients (B,) to broadcast over like (B, ...), in like's dtype/device."""
    return c.to(device=like.device, dtype=like.dtype).reshape(-1, *([1] * (like.dim() - 1)))


def q_sample(
    a0: Tensor, aT: Tensor, t: Tensor, noise: Tensor, schedule: UniDBSchedule = DEFAULT_SCHEDULE
) -> Tensor:
    """Draw a_t from the forward bridge marginal (paper Eq. 2, closed form).

    a0, aT, noise: (B, ...) of one shape; t: integer (B,). a_t = m_t a0 + (1 - m_t) aT + s_t noise.
    """
    if a0.shape != aT.shape or a0.shape != noise.shape:
        raise ValueError(f"q_sample: a0 {tuple(a0.shape)}, aT {tuple(aT.shape)}, noise {tuple(noise.shape)} must match")
    if t.shape != a0.shape[:1]:
        raise ValueError(f"q_sample: t must have shape (B,) = ({a0.shape[0]},), got {tuple(t.shape)}")
    m, s = schedule.marginal_coeffs(t)
    m, s = _per_sample(m, a0), _per_sample(s, a0)
    return m * a0 + (1 - m) * aT + s * noise


def step(
    a_s: Tensor,
    x0: Tensor,
    aT: Tensor,
    s: int,
    t: int,
    noise: Tensor | None,
    schedule: UniDBSchedule = DEFAULT_SCHEDULE,
) -> Tensor:
    """One UniDB++ data-prediction update from step s to t < s (paper Eq. 5)."""
    c_s, c_x0, c_T, delta = schedule.update_coeffs(s, t)
    out = c_s * a_s + c_x0 * x0 + c_T * aT
    if delta > 0 and noise is not None:
        out = out + delta * noise
    return out


def sample(
    x0_fn: Callable[[Tensor, Tensor], Tensor],
    aT: Tensor,
    steps: Sequence[int],
    generator: torch.Generator | None = None,
    schedule: UniDBSchedule = DEFAULT_SCHEDULE,
    callback: Callable[[dict[str, Any]], None] | None = None,
) -> Tensor:
    """UniDB++ sampler (paper Algorithm 2): start at a_T and follow the time grid ``steps`` down to 0.

    x0_fn(a_t, t) -> a0_hat, with t an integer tensor of shape (B,) holding the current step.
    aT: (B, ...). steps: integers decreasing from T to 0 (``schedule.timesteps(nfe)`` gives the paper's
    evenly spaced grid). The last update adds no noise; ``generator`` seeds the noise of the others.
    ``callback``, if given, is called after each update with {"i", "s", "t", "a_t", "x0"}.
    """
    steps = [int(u) for u in steps]
    if len(steps) < 2 or steps[0] != schedule.T or steps[-1] != 0 or any(a <= b for a, b in zip(steps, steps[1:])):
        raise ValueError(f"steps must decrease strictly from T={schedule.T} to 0, got {steps}")
    a = aT.clone()  # s_T = 0: the bridge marginal at T is the point a_T
    B = aT.shape[0]
    for i, (s, t) in enumerate(zip(steps[:-1], steps[1:])):
        x0 = x0_fn(a, torch.full((B,), s, dtype=torch.long, device=aT.device))
        noise = None
        if t > 0:
            noise = torch.randn(aT.shape, generator=generator, dtype=aT.dtype, device=aT.device)
        a = step(a, x0, aT, s, t, noise, schedule)
        if callback is not None:
            callback({"i": i, "s": s, "t": t, "a_t": a, "x0": x0})
    return a
