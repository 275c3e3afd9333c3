"""Diffusion Policy's image encoder: a ResNet-18 with GroupNorm in place of BatchNorm, trained from scratch,
with a random crop in training and a centre crop in evaluation, and a global average pool as its readout.

Shapes: images (B, To, H, W, 3) uint8 values in [0, 255] (as cameras and the dataset store them) and the
normalised state (B, To, Ds) -> (B, To * (image_features + state_out)), the U-Net's condition.

The ResNet is written out here rather than taken from torchvision: torchvision's wheels for this torch are
CUDA builds whose compiled operators do not load beside the CPU torch this package pins, and importing
torchvision then breaks diffusers too. The layers are torchvision's ResNet-18 (BasicBlock, [2, 2, 2, 2],
a 7x7 stride-2 stem and a 3x3 max-pool), with ``nn.GroupNorm(channels // 16, channels)`` where torchvision
has BatchNorm, as Diffusion Policy's ``replace_bn_with_gn`` makes it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from bridgepolicy.configs import Range, validate
from bridgepolicy.networks.encoders import mlp


DP_IMAGE_SIZE = (84, 84)  # (H, W): Diffusion Policy's images, what the datasets for image heads store


@dataclass
class ImageEncoderConfig:
    """Diffusion Policy's image encoder; the defaults are its ResNet-18 at DP's 84 x 84 with a 76 x 76 crop."""

    image_size: tuple[int, int] = DP_IMAGE_SIZE
    """(H, W) of the images the policy takes (the dataset's and the camera's)."""
    crop_size: tuple[int, int] | None = None
    """(H, W) of the crop the ResNet sees: random in training, centred in evaluation. None: 76/84 of
    image_size, rounded (DP: 76 of 84)."""
    widths: tuple[int, ...] = (64, 128, 256, 512)
    """The channels of the ResNet's stages (ResNet-18: 64, 128, 256, 512); the last is the feature size."""
    blocks: tuple[int, ...] = (2, 2, 2, 2)
    """Residual blocks per stage (ResNet-18: 2, 2, 2, 2)."""
    state_hidden: tuple[int, ...] = (64,)
    state_out: int = 64

    LIMITS: ClassVar[dict[str, Range]] = {"state_out": Range(1)}

    def __post_init__(self) -> None:
        validate(self)
        if self.crop_size is None:
            self.crop_size = tuple(round(n * 76 / 84) for n in self.image_size)
        if len(self.widths) != len(self.blocks) or not self.widths or min(*self.widths, *self.blocks) < 1:
            raise ValueError(f"widths and blocks must be positive and of one length (a stage each), got "
                             f"{self.widths} and {self.blocks}")
        if any(c > i or c < 1 for c, i in zip(self.crop_size, self.image_size)):
            raise ValueError(f"crop_size {self.crop_size} must fit inside image_size {self.image_size}")


def group_norm(channels: int) -> nn.GroupNorm:
    """Diffusion Policy's replacement for BatchNorm: groups of 16 channels (at least one group)."""
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (a 1x1 projection where the shape changes)."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = group_norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = group_norm(c_out)
        self.shortcut = (nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), group_norm(c_out))
                         if stride != 1 or c_in != c_out else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(h)) + self.shortcut(x))


class ResNet(nn.Module):
    """A ResNet of BasicBlocks with GroupNorm, globally average-pooled: (B, 3, H, W) -> (B, widths[-1])."""

    def __init__(self, widths: tuple[int, ...] = (64, 128, 256, 512), blocks: tuple[int, ...] = (2, 2, 2, 2)):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, widths[0], 7, 2, 3, bias=False), group_norm(widths[0]), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        stages, c_in = [], widths[0]
        for i, (c, n) in enumerate(zip(widths, blocks)):
            stages += [BasicBlock(c_in if j == 0 else c, c, 2 if (j == 0 and i > 0) else 1) for j in range(n)]
            c_in = c
        self.stages = nn.Sequential(*stages)
        self.out_dim = widths[-1]
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x)).mean(dim=(2, 3))


def crop(images: torch.Tensor, size: tuple[int, int], random: bool) -> torch.Tensor:
    """(N, C, H, W) -> (N, C, h, w): a random window per image (``random``) or the centred one."""
    N, _, H, W = images.shape
    h, w = size
    if (h, w) == (H, W):
        return images
    if not random:
        top, left = (H - h) // 2, (W - w) // 2
        return images[:, :, top : top + h, left : left + w]
    tops = torch.randint(0, H - h + 1, (N,), device=images.device)
    lefts = torch.randint(0, W - w + 1, (N,), device=images.device)
    rows = (tops[:, None] + torch.arange(h, device=images.device))[:, None, :, None]  # (N, 1, h, 1)
    cols = (lefts[:, None] + torch.arange(w, device=images.device))[:, None, None, :]  # (N, 1, 1, w)
    n = torch.arange(N, device=images.device)[:, None, None, None]
    c = torch.arange(images.shape[1], device=images.device)[None, :, None, None]
    return images[n, c, rows, cols]


class ImageObservationEncoder(nn.Module):
    """DP's observation encoder: each step's image through the ResNet, its state through an MLP, concatenated
    over the n_obs_steps. (B, To, H, W, 3) in [0, 255], (B, To, Ds) -> (B, To * (widths[-1] + state_out))."""

    def __init__(self, state_dim: int, n_obs_steps: int, config: ImageEncoderConfig | None = None):
        super().__init__()
        self.config = cfg = config or ImageEncoderConfig()
        # channels-last weights and inputs: a CPU's training step about a tenth faster (benchmarks/image_layout.py)
        self.resnet = ResNet(cfg.widths, cfg.blocks).to(memory_format=torch.channels_last)
        self.state_mlp = mlp([state_dim, *cfg.state_hidden, cfg.state_out])
        self.out_dim = n_obs_steps * (self.resnet.out_dim + cfg.state_out)

    def forward(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        B, To = state.shape[:2]
        x = image.flatten(0, 1).permute(0, 3, 1, 2).float() * (2 / 255) - 1  # (B * To, 3, H, W) in [-1, 1]
        x = crop(x, self.config.crop_size, random=self.training).contiguous(memory_format=torch.channels_last)
        features = self.resnet(x)
        st = self.state_mlp(state.flatten(0, 1))
        return torch.cat([features, st], dim=-1).reshape(B, -1)
