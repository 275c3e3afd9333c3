"""Diffusion Policy on images (DP, Chi et al., 2023), as the paper's 2-D baseline: DP3's head with the point
cloud replaced by an RGB image through DP's ResNet-18 (GroupNorm, random crop in training, centre crop in
evaluation, global average pool). The 1-D U-Net, the DDIM sampler and the loss are the ``diffusion`` head's,
so that the only difference from DP3 on this stack is what the policy sees.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from torch import nn

from bridgepolicy.keys import IMAGE, STATE
from bridgepolicy.networks.images import ImageEncoderConfig, ImageObservationEncoder
from bridgepolicy.policies.diffusion import DiffusionConfig, DiffusionPolicy


@dataclass
class ImageDiffusionConfig(DiffusionConfig):
    image_encoder: ImageEncoderConfig = field(default_factory=ImageEncoderConfig)
    """The image encoder; ``encoder`` (the point-cloud encoder's config) is not read by this head."""


class ImageDiffusionPolicy(DiffusionPolicy):
    name = "dp"
    config_class = ImageDiffusionConfig
    observation_keys: ClassVar[tuple[str, ...]] = (STATE, IMAGE)

    def make_encoder(self) -> nn.Module:
        c = self.config
        return ImageObservationEncoder(c.state_dim, c.n_obs_steps, c.image_encoder)

    def encode(self, obs):
        return self.encoder(obs["image"], obs["state"])
