"""The conditional 1-D temporal U-Net of Diffusion Policy / DP3, with FiLM conditioning.

Shapes: x (B, H, Da) action chunk, timestep (B,), global_cond (B, Dc) -> (B, H, Da).
Layer names follow DP3's ``ConditionalUnet1D`` so that the structure can be compared side by side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from bridgepolicy.configs import Range, validate


@dataclass
class UNetConfig:
    """Size of the 1-D U-Net. ``n_res_blocks`` is the number of residual blocks per level."""

    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    n_res_blocks: int = 2

    LIMITS: ClassVar[dict[str, Range]] = {"kernel_size": Range(1), "n_groups": Range(1), "step_embed_dim": Range(4),
                                          "n_res_blocks": Range(1)}

    def __post_init__(self) -> None:
        validate(self)
        if not self.down_dims or min(self.down_dims) < 1:
            raise ValueError(f"down_dims must be one or more positive channel counts, got {self.down_dims}")


# Named sizes. `paper` is DP3's network as used by the paper (about 255M parameters with DP3's
# 256-dim condition); `simple` is Simple DP3; `cpu` trains in minutes on two cores.
UNET_PRESETS: dict[str, UNetConfig] = {
    "cpu": UNetConfig(down_dims=(64, 128, 256)),
    "simple": UNetConfig(down_dims=(128, 256, 384), n_res_blocks=1),
    "paper": UNetConfig(down_dims=(512, 1024, 2048)),
}


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000) / (half - 1)))
        args = t.float()[:, None] * freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; the condition sets a per-channel scale and bias (FiLM) after the first."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.blocks = nn.ModuleList(
            [Conv1dBlock(c_in, c_out, kernel_size, n_groups), Conv1dBlock(c_out, c_out, kernel_size, n_groups)]
        )
        self.out_channels = c_out
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual_conv = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.blocks[0](x)
        scale, bias = self.cond_encoder(cond).unsqueeze(-1).chunk(2, dim=1)
        out = scale * out + bias
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    # False: the U-Net runs in float32 inside a bfloat16 autocast region (training precision
    # "bf16-encoders"). On this project's CPU, oneDNN's bf16 Conv1d backward at an action chunk's short
    # lengths was slower than float32's (docs/performance.md, "Lower precision").
    autocast: bool = True

    def __init__(
        self, action_dim: int, global_cond_dim: int, config: UNetConfig | None = None, input_dim: int | None = None
    ):
        """``input_dim`` (default ``action_dim``) lets extra per-step channels enter beside the chunk."""
        super().__init__()
        cfg = config or UNetConfig()
        self.config = cfg
        dims = [input_dim or action_dim, *cfg.down_dims]
        k, g = cfg.kernel_size, cfg.n_groups
        dsed = cfg.step_embed_dim
        self.diffusion_step_encoder = nn.Sequential(
            SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed)
        )
        cond_dim = dsed + global_cond_dim

        def res(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(c_in, c_out, cond_dim, k, g)

        def level(c_in: int, c_out: int) -> list[nn.Module]:
            return [res(c_in, c_out)] + [res(c_out, c_out) for _ in range(cfg.n_res_blocks - 1)]

        in_out = list(zip(dims[:-1], dims[1:]))
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([res(mid, mid) for _ in range(cfg.n_res_blocks)])
        self.down_modules = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(
                nn.ModuleList([*level(c_in, c_out), nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, 2, 1)])
            )
        self.up_modules = nn.ModuleList()
        # As in DP3, every up level upsamples and the finest skip connection goes unused.
        for c_in, c_out in reversed(in_out[1:]):
            self.up_modules.append(nn.ModuleList([*level(2 * c_out, c_in), nn.ConvTranspose1d(c_in, c_in, 4, 2, 1)]))
        start = dims[1]
        self.final_conv = nn.Sequential(Conv1dBlock(start, start, k, g), nn.Conv1d(start, action_dim, 1))
        self.n_downsamples = len(in_out) - 1

    def forward(self, x: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        # x: (B, H, input_dim) -> (B, input_dim, H); returns (B, H, action_dim)
        if not self.autocast and torch.is_autocast_enabled(x.device.type):
            with torch.autocast(x.device.type, enabled=False):
                return self._forward(x.float(), timestep, global_cond.float())
        return self._forward(x, timestep, global_cond)

    def _forward(self, x: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        H = x.shape[1]
        if H % (2**self.n_downsamples):
            raise ValueError(
                f"horizon {H} must be divisible by 2**{self.n_downsamples} for a U-Net with "
                f"{len(self.config.down_dims)} levels"
            )
        x = x.transpose(1, 2)
        if timestep.dim() == 0:
            timestep = timestep.expand(x.shape[0])
        cond = torch.cat([self.diffusion_step_encoder(timestep), global_cond], dim=-1)
        skips = []
        for *blocks, down in self.down_modules:
            for block in blocks:
                x = block(x, cond)
            skips.append(x)
            x = down(x)
        for block in self.mid_modules:
            x = block(x, cond)
        for *blocks, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            for block in blocks:
                x = block(x, cond)
            x = up(x)
        return self.final_conv(x).transpose(1, 2)
