"""Observation encoders shared by every policy head (DP3's point encoder and state MLP).

Shapes: point cloud (B, N, 3) -> (B, out_dim); state (B, Ds) -> (B, state_out_dim).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from bridgepolicy.configs import Range, validate


@dataclass
class EncoderConfig:
    """DP3's observation encoder: a per-point MLP with LayerNorm, max-pool and a projection."""

    point_hidden: tuple[int, ...] = (64, 128, 256)
    point_out: int = 64
    state_hidden: tuple[int, ...] = (64,)
    state_out: int = 64

    LIMITS: ClassVar[dict[str, Range]] = {"point_out": Range(1), "state_out": Range(1)}

    def __post_init__(self) -> None:
        validate(self)
        if min((*self.point_hidden, *self.state_hidden), default=0) < 1 or not self.point_hidden:
            raise ValueError(f"point_hidden and state_hidden must be positive layer widths, got {self.point_hidden} "
                             f"and {self.state_hidden}")


def mlp(dims: list[int], layer_norm: bool = False, final_activation: bool = False) -> nn.Sequential:
    """Linear layers through ``dims``, ReLU between (and LayerNorm before each ReLU if asked)."""
    layers: list[nn.Module] = []
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(d_in, d_out))
        if i < len(dims) - 2 or final_activation:
            if layer_norm:
                layers.append(nn.LayerNorm(d_out))
            # in place: neither Linear's nor LayerNorm's backward reads its output, so the same gradients
            # with one activation tensor less to write and read (the per-point MLP is memory-bound)
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def max_over_points(point_mlp: nn.Sequential, points: torch.Tensor) -> torch.Tensor:
    """Max over the point axis (-2) of ``point_mlp(points)``, for a per-point MLP that ends in ReLU.

    The same values as pooling the MLP's output, computed more cheaply: ReLU commutes with max, so it runs
    on the pooled (clouds x channels) tensor instead of the (clouds x points x channels) one, and its
    gradient is the same (a channel whose maximum is not positive passes none either way). In float32 the
    pool is ``amax``, whose backward shares a tied maximum's gradient between the tied points; under bf16
    autocast (the fast path) it is ``max``, whose backward gives it to one of them and skips the equality
    mask, the tie count and the division over the whole tensor (a sizeable share of a training step of the `cpu`
    preset). The gradients differ only where points tie for a channel's maximum: rare in float32, common in
    bfloat16, whose 8-bit mantissa rounds many points' features to the same value."""
    *body, last = point_mlp
    if not isinstance(last, nn.ReLU):
        raise TypeError(f"max_over_points needs a per-point MLP that ends in ReLU, got {type(last).__name__} last")
    h = points
    for layer in body:
        h = layer(h)
    pooled = h.max(dim=-2).values if torch.is_autocast_enabled(h.device.type) else h.amax(dim=-2)
    return torch.relu(pooled)


class PointNetEncoder(nn.Module):
    """DP3's encoder: per point Linear -> LayerNorm -> ReLU through ``hidden``, max over points,
    then Linear -> LayerNorm to ``out_dim``. Max-pooling makes it blind to duplicated points."""

    def __init__(self, in_channels: int = 3, hidden: tuple[int, ...] = (64, 128, 256), out_dim: int = 64):
        super().__init__()
        self.point_mlp = mlp([in_channels, *hidden], layer_norm=True, final_activation=True)
        self.projection = nn.Sequential(nn.Linear(hidden[-1], out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        # points: (B, N, C) -> (B, out_dim)
        return self.projection(max_over_points(self.point_mlp, points))


class ObservationEncoder(nn.Module):
    """Encodes n_obs_steps of (point cloud, state) into DP3's global condition.

    (B, To, N, C), (B, To, Ds) -> (B, To * (point_out + state_out)).
    """

    def __init__(self, state_dim: int, point_channels: int, n_obs_steps: int, config: EncoderConfig | None = None):
        super().__init__()
        cfg = config or EncoderConfig()
        self.point_encoder = PointNetEncoder(point_channels, cfg.point_hidden, cfg.point_out)
        self.state_mlp = mlp([state_dim, *cfg.state_hidden, cfg.state_out])
        self.out_dim = n_obs_steps * (cfg.point_out + cfg.state_out)

    def forward(self, point_cloud: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        B, To = state.shape[:2]
        pc = self.point_encoder(point_cloud.flatten(0, 1))  # (B * To, point_out)
        st = self.state_mlp(state.flatten(0, 1))  # (B * To, state_out)
        return torch.cat([pc, st], dim=-1).reshape(B, To * (pc.shape[-1] + st.shape[-1]))
