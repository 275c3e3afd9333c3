"""VITA's networks (Gao et al., 2025): an action autoencoder and a time-modulated residual MLP for the flow.

Shapes: action chunk (B, H, Da) <-> action latent (B, D); flow network (B, D), t (B,) -> velocity (B, D).
The layer types and their order follow VITA's configuration for its policy (a strided 1-D CNN encoder, an
MLP decoder, a flow network of adaLN-modulated residual MLP blocks); the widths are arguments, so that a
preset scales them as it scales the U-Net of the other heads.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalTime(nn.Module):
    """t (B,) in [0, 1], used as it is (no scaling, as VITA does) -> (B, dim) of sines and cosines."""

    def __init__(self, dim: int):
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"the time embedding needs an even size >= 4, got {dim}")
        half = dim // 2
        self.register_buffer("freqs", torch.exp(-math.log(10000) * torch.arange(half) / (half - 1)), persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


def _mlp_block(dim: int, hidden: int, activation: type[nn.Module] = nn.GELU) -> nn.Sequential:
    """Linear -> activation -> Linear (timm's ``Mlp`` without dropout, as VITA uses it)."""
    return nn.Sequential(nn.Linear(dim, hidden), activation(), nn.Linear(hidden, dim))


class ActionEncoder(nn.Module):
    """VITA's CNN action encoder: ``layers`` Conv1d (kernel 5, stride 2) + ReLU over time, then a Linear to
    the latent. Orthogonal initialisation, zero biases, as VITA. (B, H, Da) -> (B, latent_dim)."""

    def __init__(self, horizon: int, action_dim: int, latent_dim: int, hidden: int, layers: int = 4):
        super().__init__()
        convs: list[nn.Module] = []
        length, channels = horizon, action_dim
        for _ in range(layers):
            convs += [nn.Conv1d(channels, hidden, kernel_size=5, stride=2, padding=2), nn.ReLU()]
            channels, length = hidden, (length - 1) // 2 + 1  # the conv's output length at stride 2, padding 2
        self.convs = nn.Sequential(*convs)
        self.project = nn.Linear(hidden * length, latent_dim)
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Conv1d)):
                nn.init.orthogonal_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        h = self.convs(action.transpose(1, 2))  # (B, hidden, length)
        return self.project(h.flatten(1))


class ActionDecoder(nn.Module):
    """VITA's MLP decoder: Linear to ``hidden``, ``layers`` MLP blocks (no residual, no norm), Linear to the
    flattened chunk. (B, latent_dim) -> (B, H, Da)."""

    def __init__(self, horizon: int, action_dim: int, latent_dim: int, hidden: int, layers: int = 4):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.net = nn.Sequential(nn.Linear(latent_dim, hidden), *[_mlp_block(hidden, hidden) for _ in range(layers)],
                                 nn.Linear(hidden, horizon * action_dim))
        _xavier(self)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z).reshape(-1, self.horizon, self.action_dim)


class ModulatedBlock(nn.Module):
    """x + gamma(t) * MLP(LayerNorm(x) * (1 + scale(t)) + shift(t)): VITA's flow-network layer (adaLN)."""

    def __init__(self, dim: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = _mlp_block(dim, int(dim * mlp_ratio), lambda: nn.GELU(approximate="tanh"))
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))

    def forward(self, x: torch.Tensor, t_emb: torch.Tensor) -> torch.Tensor:
        gamma, scale, shift = self.modulation(t_emb).chunk(3, dim=-1)
        return x + gamma * self.mlp(self.norm(x) * (1 + scale) + shift)


class FlowNet(nn.Module):
    """VITA's velocity network: (B, D), t (B,) -> (B, D). Input Linear, ``layers`` modulated residual blocks,
    LayerNorm, output Linear; t embedded by sines and an MLP (Linear, Mish, Linear)."""

    def __init__(self, latent_dim: int, hidden: int, layers: int = 4, mlp_ratio: float = 4.0, time_dim: int = 256):
        super().__init__()
        self.input = nn.Linear(latent_dim, hidden)
        self.time = nn.Sequential(SinusoidalTime(time_dim), nn.Linear(time_dim, 4 * time_dim), nn.Mish(),
                                  nn.Linear(4 * time_dim, hidden))
        self.blocks = nn.ModuleList([ModulatedBlock(hidden, mlp_ratio) for _ in range(layers)])
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, latent_dim))
        # VITA zeroes each block's modulation and then re-initialises every Linear (Xavier) over it, so the
        # modulations start Xavier-initialised; the time MLP's two Linears get N(0, 0.02)
        _xavier(self)
        for layer in (self.time[1], self.time[3]):
            nn.init.normal_(layer.weight, std=0.02)

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        h, t_emb = self.input(x), self.time(t)
        for block in self.blocks:
            h = block(h, t_emb)
        return self.out(h)


def _xavier(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)
