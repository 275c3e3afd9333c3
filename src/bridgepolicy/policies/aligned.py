"""The semantic aligner as a part of any head (paper Table 5: "the aligner and the modality fusion unchanged,
different policy heads").

``AlignerMixin`` gives a head the aligner of Section 3.2 and its training: z_obs = aligner(cloud, state) of
the action chunk's shape, kept close to the actions by alpha * L_align until ``freeze_aligner_at`` of
training, after which the aligner is frozen. BridgePolicy uses z_obs as the bridge's endpoint a_T.
``PriorAsCondition`` is how the other heads use it: the flattened z_obs joins the U-Net's condition, so that
DP3's diffusion and the regression head see the same observation prior, trained the same way, and only
the head differs. The heads ``diffusion-aligned`` and ``regression-aligned`` are those two.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch

from bridgepolicy.configs import Range
from bridgepolicy.networks.aligner import AlignerConfig, SemanticAligner, alignment_loss
from bridgepolicy.policies.base import PolicyConfig
from bridgepolicy.policies.diffusion import DiffusionConfig, DiffusionPolicy
from bridgepolicy.policies.regression import RegressionConfig, RegressionPolicy


@dataclass
class AlignedConfig(PolicyConfig):
    """The aligner and its training, shared by every head that has one."""

    alpha: float = 1.0
    """The weight of L_align in the loss."""
    clip_tau: float = 1.0
    """The temperature of the CLIP loss L_align."""
    freeze_aligner_at: float = 50 / 3000
    """The fraction of training after which the aligner is frozen (the paper: after 50 of 3000 epochs); 1
    never freezes it."""
    aligner: AlignerConfig = field(default_factory=AlignerConfig)

    LIMITS: ClassVar[dict[str, Range]] = {
        **PolicyConfig.LIMITS, "alpha": Range(0), "clip_tau": Range(0, open_low=True), "freeze_aligner_at": Range(0, 1),
    }


class AlignerMixin:
    """A policy head with the semantic aligner (put it before the head's class in the bases)."""

    config: AlignedConfig

    def __init__(self, config: AlignedConfig, **kwargs: Any):
        super().__init__(config, **kwargs)  # the shared stack first: its weights are drawn before the aligner's
        c = config
        self.aligner = SemanticAligner(c.state_dim, c.point_channels, c.n_obs_steps, c.horizon, c.action_dim,
                                       c.aligner)
        self.aligner_frozen = False

    def on_train_step(self, step: int, total_steps: int) -> None:
        frozen = step >= self.config.freeze_aligner_at * total_steps
        if frozen != self.aligner_frozen:
            self.aligner.requires_grad_(not frozen)
            self.aligner_frozen = frozen

    def observation_prior(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """z_obs (B, H, Da) from the normalised observation; not detached (L_head trains the aligner too)."""
        return self.aligner(obs["point_cloud"], obs["state"])

    def with_alignment(self, loss: torch.Tensor, metrics: dict[str, torch.Tensor], action: torch.Tensor,
                       z_obs: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """loss + alpha * L_align(action, z_obs) while the aligner trains; metrics["loss"] is the total."""
        c = self.config
        if not self.aligner_frozen and c.alpha > 0:
            l_align = alignment_loss(action, z_obs, c.clip_tau)
            loss = loss + c.alpha * l_align
            metrics["loss_align"] = l_align.detach()
        metrics["loss"] = loss.detach()
        return loss, metrics


class PriorAsCondition(AlignerMixin):
    """The head's U-Net reads [encoder features ; flattened z_obs] as its condition."""

    def extra_cond_dim(self) -> int:
        return self.config.horizon * self.config.action_dim

    def _condition(self, cond: torch.Tensor, z_obs: torch.Tensor) -> torch.Tensor:
        return torch.cat([cond, z_obs.flatten(1).to(cond.dtype)], dim=-1)

    def compute_loss(self, action, cond, obs):
        z_obs = self.observation_prior(obs)
        loss, metrics = super().compute_loss(action, self._condition(cond, z_obs), obs)
        return self.with_alignment(loss, {"loss_head": metrics["loss"]}, action, z_obs)

    def generate(self, cond, obs, generator):
        return super().generate(self._condition(cond, self.observation_prior(obs)), obs, generator)


@dataclass
class AlignedDiffusionConfig(DiffusionConfig, AlignedConfig):
    LIMITS: ClassVar[dict[str, Range]] = {**DiffusionConfig.LIMITS, **AlignedConfig.LIMITS}
    CHOICES: ClassVar[dict[str, tuple]] = {**DiffusionConfig.CHOICES, **AlignedConfig.CHOICES}


class AlignedDiffusionPolicy(PriorAsCondition, DiffusionPolicy):
    """DP3's diffusion head with BridgePolicy's aligner: z_obs joins the condition (paper Table 5, "Diffusion")."""

    name = "diffusion-aligned"
    config_class = AlignedDiffusionConfig


@dataclass
class AlignedRegressionConfig(RegressionConfig, AlignedConfig):
    LIMITS: ClassVar[dict[str, Range]] = {**RegressionConfig.LIMITS, **AlignedConfig.LIMITS}
    CHOICES: ClassVar[dict[str, tuple]] = {**RegressionConfig.CHOICES, **AlignedConfig.CHOICES}


class AlignedRegressionPolicy(PriorAsCondition, RegressionPolicy):
    """The regression head with BridgePolicy's aligner: z_obs joins the condition (paper Table 5, "Regression")."""

    name = "regression-aligned"
    config_class = AlignedRegressionConfig
