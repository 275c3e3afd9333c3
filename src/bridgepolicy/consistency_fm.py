"""Consistency flow matching as FlowPolicy uses it (one-step sampling), as plain tensor functions.

Convention of FlowPolicy / Consistency-FM: x_t = t * x_1 + (1 - t) * x_0 with x_0 ~ N(0, I) at t = 0 and
the data x_1 at t = 1. Time is split into segments; within a segment the network's velocity v(x_t, t)
extrapolates to the segment end, f_t = x_t + (end - t) v_t, and the loss asks f to agree at two nearby
times t and r = min(t + delta, 1):

    L = |f_t - f_r|^2 + alpha * 1[end - t > 1.01 delta] |v_t - v_r|^2.

As in FlowPolicy, the only anchor to the data is at r = 1 (``boundary``), where f_r is the known point
of the straight path; elsewhere f_r is the network's own extrapolation, also when r has crossed into the
next segment. The r-branch is computed without gradient (Consistency-FM's stop-gradient target); the original
FlowPolicy code lets it carry gradient, which ``target_grad=True`` reproduces.
"""

from __future__ import annotations

from typing import Callable

import torch

Tensor = torch.Tensor
VelocityFn = Callable[[Tensor, Tensor], Tensor]


def consistency_fm_loss(
    v_fn: VelocityFn,
    x1: Tensor,
    noise: Tensor,
    t: Tensor,
    delta: float = 1e-2,
    num_segments: int = 2,
    alpha: float = 1e-5,
    target_grad: bool = False,
    boundary: float = 1.0,
) -> Tensor:
    """x1: data (B, ...); noise: x_0 (B, ...); t: (B,) in [eps, 1]; v_fn(x, t) -> velocity (B, ...)."""
    view = (-1,) + (1,) * (x1.dim() - 1)
    r = (t + delta).clamp(max=1.0)
    bounds = torch.linspace(0, 1, num_segments + 1, device=t.device, dtype=t.dtype)
    end = bounds[torch.searchsorted(bounds, t, side="left").clamp(min=1)]
    tt, rr, ee = t.view(view), r.view(view), end.view(view)
    x_t = tt * x1 + (1 - tt) * noise
    x_r = rr * x1 + (1 - rr) * noise
    x_end = ee * x1 + (1 - ee) * noise
    v_t = v_fn(x_t, t)
    with torch.set_grad_enabled(target_grad and torch.is_grad_enabled()):
        v_r = v_fn(x_r, r)
    f_t = x_t + (ee - tt) * v_t
    inside = rr < boundary
    f_r = torch.where(inside, x_r + (ee - rr) * v_r, x_end)
    mask = (((end - t) > 1.01 * delta) & (r < boundary)).to(x1.dtype).view(view)
    per_elem = (f_t - f_r) ** 2 + alpha * mask * (v_t - v_r) ** 2
    return per_elem.mean()


def sample_euler(v_fn: VelocityFn, noise: Tensor, nfe: int = 1) -> Tensor:
    """Integrate dx/dt = v(x, t) from t = 0 (noise) to 1 (data) with nfe Euler steps."""
    x = noise
    dt = 1.0 / nfe
    for i in range(nfe):
        t = torch.full((x.shape[0],), i * dt, device=x.device, dtype=x.dtype)
        x = x + dt * v_fn(x, t)
    return x
