"""A minimal optimisation loop shared by every head (AdamW, cosine schedule with warmup)."""

from __future__ import annotations

from typing import Any, Callable

import torch
from diffusers.optimization import get_scheduler

from bridgepolicy.policies.base import Policy


def fit(
    policy: Policy,
    next_batch: Callable[[], dict[str, Any]],
    steps: int,
    lr: float = 1e-4,
    weight_decay: float = 1e-6,
    warmup_steps: int = 500,
    betas: tuple[float, float] = (0.95, 0.999),
    progress: Callable[[int, dict[str, float]], None] | None = None,
) -> list[dict[str, float]]:
    """Take ``steps`` gradient steps on batches from ``next_batch()``; returns the per-step metrics."""
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=lr, betas=betas, weight_decay=weight_decay)
    sched = get_scheduler("cosine", opt, num_warmup_steps=min(warmup_steps, steps // 10), num_training_steps=steps)
    history = []
    for step in range(steps):
        policy.on_train_step(step, steps)
        loss, metrics = policy(next_batch())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        history.append(metrics)
        if progress is not None:
            progress(step, metrics)
    policy.eval()
    return history
