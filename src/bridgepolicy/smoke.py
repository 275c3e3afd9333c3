"""A short training run on the synthetic two-mode problem: the first job to run on a new machine.

It trains one head for a few hundred steps on two cores, measures whether its samples cover both
modes, saves the policy, loads it back and checks that the reloaded copy predicts the same actions.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from bridgepolicy.data.dataset import InMemoryWindows
from bridgepolicy.data.synthetic import TwoModeProblem
from bridgepolicy.keys import STATE
from bridgepolicy.policies import POLICIES, Policy, load_policy, reads_images
from bridgepolicy.train import EvalSettings, TrainConfig, train


def tiny_overrides(problem: TwoModeProblem, head: str) -> dict[str, Any]:
    """A model small enough to learn the synthetic problem in seconds on a CPU."""
    o: dict[str, Any] = dict(
        state_dim=problem.state_dim,
        action_dim=problem.action_dim,
        horizon=problem.horizon,
        n_obs_steps=problem.n_obs_steps,
        n_points=problem.n_points,
        unet=dict(down_dims=[32, 64], step_embed_dim=32),
        encoder=dict(point_hidden=[32, 32], point_out=32, state_out=32),
    )
    if "aligner" in {f.name for f in dataclasses.fields(POLICIES[head].config_class)}:  # the heads with the aligner
        o["aligner"] = dict(point_hidden=[32])
    if reads_images(head):  # a two-stage ResNet 16/32 wide on the problem's images, cropped by 2 pixels
        S = problem.image_size
        o["image_encoder"] = dict(image_size=[S, S], crop_size=[S - 2, S - 2], widths=[16, 32], blocks=[1, 1],
                                  state_out=32)
    return o


def problem_for(head: str) -> TwoModeProblem:
    """The two-mode problem, with 16 x 16 images of its state for a head that reads images."""
    return TwoModeProblem(image_size=16 if reads_images(head) else 0)


def two_mode_config(head: str, problem: TwoModeProblem, steps: int, seed: int, out: str | Path,
                    lr: float = 1e-3, batch_size: int = 256, **overrides: Any) -> TrainConfig:
    """The training config of a smoke run: the product's loop (AdamW, cosine warmup, EMA) at a tiny size."""
    return TrainConfig(
        head=head, policy={**tiny_overrides(problem, head), **overrides}, steps=steps, batch_size=batch_size,
        lr=lr, warmup_steps=min(50, steps // 10), seed=seed, out=str(out), checkpoint_every=steps, threads=0,
        progress=False, eval=EvalSettings(final=False),
    )


def train_two_modes(
    head: str,
    steps: int = 300,
    seed: int = 0,
    lr: float = 1e-3,
    batch_size: int = 256,
    problem: TwoModeProblem | None = None,
    out: str | Path | None = None,
    **overrides: Any,
) -> tuple[Policy, list[dict[str, float]]]:
    """Train ``head`` on fresh samples of the two-mode problem (up to 65,536, then they repeat) with
    ``bridgepolicy.train.train``; returns the EMA policy and the per-step metrics."""
    problem = problem or problem_for(head)
    n = min(steps * batch_size, 65_536)
    windows = InMemoryWindows(problem.batch(n, torch.Generator().manual_seed(seed)), attrs={"source": "two-mode"})
    with tempfile.TemporaryDirectory() as tmp:
        config = two_mode_config(head, problem, steps, seed, out or tmp, lr, batch_size, **overrides)
        result = train(config, data=windows)
    return result.policy, result.history


def mode_coverage(
    policy: Policy, problem: TwoModeProblem | None = None, n_obs: int = 64, per_obs: int = 16, seed: int = 1
) -> dict[str, float]:
    """Sample per_obs chunks for each of n_obs held-out observations and measure the modes they hit."""
    problem = problem or problem_for(policy.name)
    obs = problem.observations(n_obs, torch.Generator().manual_seed(seed))
    obs = {k: v.repeat_interleave(per_obs, 0) for k, v in obs.items()}
    chunks = policy.predict_action_chunk(obs, torch.Generator().manual_seed(seed + 1))
    return problem.mode_statistics(chunks, obs[STATE])


def run_smoke(head: str = "bridge", steps: int = 300, out: str | Path = "outputs/smoke", seed: int = 0) -> dict:
    torch.set_num_threads(min(torch.get_num_threads(), 2))
    problem = problem_for(head)
    t0 = time.perf_counter()
    out = Path(out) / head
    policy, history = train_two_modes(head, steps, seed, problem=problem, out=out)
    train_s = time.perf_counter() - t0
    stats = mode_coverage(policy, problem)
    reloaded = load_policy(out / "policy")
    obs = problem.observations(8, torch.Generator().manual_seed(7))
    same = torch.equal(
        policy.predict_action_chunk(obs, torch.Generator().manual_seed(3)),
        reloaded.predict_action_chunk(obs, torch.Generator().manual_seed(3)),
    )
    return {
        "head": head,
        "steps": steps,
        "train_seconds": round(train_s, 1),
        "final_loss": round(history[-1]["loss"], 4),
        **{k: round(v, 3) for k, v in stats.items()},
        "checkpoint": str(out / "policy"),
        "reload_identical": same,
    }
