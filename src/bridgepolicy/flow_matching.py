"""Conditional flow matching between two sample sets, with minibatch optimal-transport pairing (OT-CFM),
as plain tensor functions: what VITA trains its latent flow with.

Convention (as ``consistency_fm``): x_t = t * x_1 + (1 - t) * x_0, the source x_0 at t = 0 and the target
x_1 at t = 1; with sigma = 0 the path is straight and its velocity is u = x_1 - x_0 (Tong et al., 2024,
"Improving and generalizing flow-based generative models with minibatch optimal transport"). The loss is
E_t |v(x_t, t) - u|^2 with t ~ U(0, 1). Samples come from ``consistency_fm.sample_euler``.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from bridgepolicy.consistency_fm import VelocityFn

Tensor = torch.Tensor


def ot_permutation(x0: Tensor, x1: Tensor) -> Tensor:
    """The permutation ``p`` that pairs x0[i] with x1[p[i]] at the least total squared distance: the exact
    optimal-transport plan between two equal-size batches (B, D) with uniform weights, which is a
    permutation (solved as an assignment problem)."""
    if x0.shape != x1.shape or x0.dim() != 2:
        raise ValueError(f"OT pairing needs two batches of the same shape (B, D), got {tuple(x0.shape)} and "
                         f"{tuple(x1.shape)}")
    cost = torch.cdist(x0.detach().float(), x1.detach().float()).pow(2).cpu().numpy()
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(len(rows), dtype=np.int64)
    perm[rows] = cols
    return torch.from_numpy(perm).to(x1.device)


def cfm_loss(v_fn: VelocityFn, x0: Tensor, x1: Tensor, t: Tensor) -> Tensor:
    """Flow matching on the straight path from x0 (B, D) to x1 (B, D) at times t (B,): mean |v - (x1 - x0)|^2."""
    tt = t.view(-1, *([1] * (x0.dim() - 1))).to(x0.dtype)
    x_t = tt * x1 + (1 - tt) * x0
    return (v_fn(x_t, t) - (x1 - x0)).pow(2).mean()
