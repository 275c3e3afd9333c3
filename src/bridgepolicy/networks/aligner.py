"""The semantic aligner of BridgePolicy (paper Section 3.2, Eqs. 6-8).

It maps the observation to z_obs, a tensor of the action chunk's shape (B, H, Da) that serves as the
bridge endpoint a_T.

Token shapes for the cross-attention of Eq. 7, z_obs = softmax(z_pc z_s^T / sqrt(d_s)) z_s:
  * z_s  = MLP_phi1(o_s): the To stacked states (B, To * Ds) -> (B, L, Da), L = ``n_state_tokens``
    keys that are also the values, so d_s = Da;
  * z_pc = MLP_phi2(o_pc): a per-point MLP with LayerNorm, max-pooled over points, for each of the
    To clouds, then a linear map to (B, H, Da): H queries, one per step of the chunk;
  * softmax over the L state tokens: (B, H, L) @ (B, L, Da) -> (B, H, Da), the action-chunk shape.
The ``concat`` variant (paper Table 3) replaces the attention by a linear map of [z_pc ; z_s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from bridgepolicy.configs import Range, validate
from bridgepolicy.networks.encoders import max_over_points, mlp

FUSIONS = ("cross_attention", "concat")


@dataclass
class AlignerConfig:
    fusion: str = "cross_attention"
    point_hidden: tuple[int, ...] = (64, 64)
    state_hidden: tuple[int, ...] = (64,)
    n_state_tokens: int = 8

    LIMITS: ClassVar[dict[str, Range]] = {"n_state_tokens": Range(1)}

    def __post_init__(self) -> None:
        validate(self)


class SemanticAligner(nn.Module):
    def __init__(
        self,
        state_dim: int,
        point_channels: int,
        n_obs_steps: int,
        horizon: int,
        action_dim: int,
        config: AlignerConfig | None = None,
    ):
        super().__init__()
        cfg = config or AlignerConfig()
        if cfg.fusion not in FUSIONS:
            raise ValueError(f"aligner fusion must be one of {FUSIONS}, got {cfg.fusion!r}")
        self.config = cfg
        self.horizon, self.action_dim, self.L = horizon, action_dim, cfg.n_state_tokens
        # MLP_phi1: state encoder; MLP_phi2: per-point MLP with LayerNorm (paper Eq. 6)
        self.state_mlp = mlp([n_obs_steps * state_dim, *cfg.state_hidden, self.L * action_dim])
        self.point_mlp = mlp([point_channels, *cfg.point_hidden], layer_norm=True, final_activation=True)
        self.point_proj = nn.Linear(n_obs_steps * cfg.point_hidden[-1], horizon * action_dim)
        if cfg.fusion == "concat":
            self.fuse = nn.Linear((horizon + self.L) * action_dim, horizon * action_dim)

    def forward(self, point_cloud: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        # point_cloud (B, To, N, C), state (B, To, Ds) -> z_obs (B, H, Da)
        B = state.shape[0]
        H, Da = self.horizon, self.action_dim
        z_s = self.state_mlp(state.reshape(B, -1)).reshape(B, self.L, Da)
        pooled = max_over_points(self.point_mlp, point_cloud)  # (B, To, hidden)
        z_pc = self.point_proj(pooled.reshape(B, -1)).reshape(B, H, Da)
        if self.config.fusion == "concat":
            return self.fuse(torch.cat([z_pc.reshape(B, -1), z_s.reshape(B, -1)], -1)).reshape(B, H, Da)
        attn = torch.softmax(z_pc @ z_s.transpose(1, 2) / math.sqrt(Da), dim=-1)  # (B, H, L), Eq. 7
        return attn @ z_s


def clip_loss(x: torch.Tensor, y: torch.Tensor, tau: float) -> torch.Tensor:
    """L_clip(x, y) of paper Eq. 8: -1/n sum_j log( exp(x_j.y_j / tau) / sum_i exp(x_i.y_j / tau) ).

    x, y: (n, D) (chunks flattened). The softmax runs over the x_i for each y_j.
    """
    logits = x @ y.T / tau  # [i, j] = x_i . y_j / tau
    return F.cross_entropy(logits.T, torch.arange(x.shape[0], device=x.device))


def alignment_loss(a: torch.Tensor, z_obs: torch.Tensor, tau: float) -> torch.Tensor:
    """L_align = L_clip(a, z_obs) + L_clip(z_obs, a) (paper Eq. 8), on flattened chunks (B, H * Da)."""
    a, z = a.flatten(1), z_obs.flatten(1)
    return clip_loss(a, z, tau) + clip_loss(z, a, tau)
