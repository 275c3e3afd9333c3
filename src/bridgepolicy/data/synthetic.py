"""A synthetic two-mode imitation problem, for smoke runs and learning tests.

Each observation (a state s in [-1, 1]^Ds, a small point cloud around (s_0, s_1, 0) and, with
``image_size``, an RGB image of a bright spot at (s_0, s_1)) admits two
equally likely action chunks, base(s) + d and base(s) - d, with d a fixed (H, Da) chunk. A policy that
models the action distribution must produce both; one that regresses the mean produces base(s), which
is neither.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from bridgepolicy.keys import ACTION, IMAGE, POINT_CLOUD, STATE


@dataclass(frozen=True)
class TwoModeProblem:
    state_dim: int = 2
    action_dim: int = 2
    horizon: int = 8
    n_obs_steps: int = 2
    n_points: int = 32
    offset: float = 0.6  # amplitude of the mode offset d
    image_size: int = 0  # > 0: observations also hold (image_size x image_size) RGB images, for image heads

    def mode_offset(self) -> torch.Tensor:
        """d: (H, Da). Modes are base +- d."""
        h = torch.arange(self.horizon, dtype=torch.float32) / max(self.horizon - 1, 1)
        cols = [torch.cos(math.pi * (h + k / self.action_dim)) for k in range(self.action_dim)]
        d = torch.stack(cols, dim=-1)
        return self.offset * d / d.pow(2).mean().sqrt()

    def base(self, state: torch.Tensor) -> torch.Tensor:
        """The mean of the two modes for the last observed state (B, Ds) -> (B, H, Da)."""
        ramp = torch.linspace(0.5, 1.0, self.horizon)[:, None]
        coords = state[:, : self.action_dim]
        if coords.shape[1] < self.action_dim:
            coords = torch.nn.functional.pad(coords, (0, self.action_dim - coords.shape[1]))
        return 0.5 * ramp * coords[:, None, :]

    def observations(self, n: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        To, Ds, N = self.n_obs_steps, self.state_dim, self.n_points
        s = torch.rand(n, 1, Ds, generator=generator) * 2 - 1
        state = s + 0.02 * torch.randn(n, To, Ds, generator=generator)
        centre = torch.zeros(n, To, 1, 3)
        centre[..., : min(Ds, 3)] = state[..., None, : min(Ds, 3)]
        pc = centre + 0.05 * torch.randn(n, To, N, 3, generator=generator)
        obs = {STATE: state, POINT_CLOUD: pc}
        if self.image_size:
            obs[IMAGE] = self._spot_images(state)
        return obs

    def _spot_images(self, state: torch.Tensor) -> torch.Tensor:
        """(n, To, S, S, 3) values in [0, 255]: a Gaussian spot (sigma S/10) at pixel ((s_0 + 1) / 2, (s_1 + 1) / 2)
        of the image, in every channel."""
        S = self.image_size
        grid = torch.linspace(-1, 1, S)
        x = state[..., 0, None, None]  # (n, To, 1, 1)
        y = state[..., 1, None, None] if state.shape[-1] >= 2 else torch.zeros_like(x)
        d2 = (grid[None, None, None, :] - x) ** 2 + (grid[None, None, :, None] - y) ** 2
        spot = torch.exp(-d2 / (2 * 0.2**2))
        return (255 * spot).round()[..., None].expand(*spot.shape, 3).contiguous()

    def batch(self, n: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        obs = self.observations(n, generator)
        sign = torch.randint(0, 2, (n, 1, 1), generator=generator).float() * 2 - 1
        obs[ACTION] = self.base(obs[STATE][:, -1]) + sign * self.mode_offset()
        return obs

    def mode_statistics(self, chunks: torch.Tensor, state: torch.Tensor) -> dict[str, float]:
        """For predicted chunks (B, H, Da) and the states they came from (B, To, Ds): the share of samples
        nearest the + mode, the share within 0.25 |d| (RMS) of either mode, and RMS distances."""
        base = self.base(state[:, -1])
        d = self.mode_offset()
        rms = lambda x: x.pow(2).mean(dim=(1, 2)).sqrt()  # noqa: E731
        to_plus, to_minus, to_mean = rms(chunks - base - d), rms(chunks - base + d), rms(chunks - base)
        nearest = torch.minimum(to_plus, to_minus)
        return {
            "frac_plus": (to_plus < to_minus).float().mean().item(),
            "frac_near_mode": (nearest < 0.25 * self.offset).float().mean().item(),
            "rms_to_nearest_mode": nearest.mean().item(),
            "rms_to_mean": to_mean.mean().item(),
        }
