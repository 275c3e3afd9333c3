"""Regression head: the same encoder and U-Net predict the chunk directly (paper Table 5)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from bridgepolicy.policies.base import LOSS_NORMS, Policy, PolicyConfig, norm_loss


@dataclass
class RegressionConfig(PolicyConfig):
    loss: str = "l2"  # "l1" or "l2"

    CHOICES: ClassVar[dict[str, tuple]] = {**PolicyConfig.CHOICES, "loss": LOSS_NORMS}


class RegressionPolicy(Policy):
    name = "regression"
    config_class = RegressionConfig

    def _predict(self, cond: torch.Tensor) -> torch.Tensor:
        # The U-Net sees a zero chunk at step 0: its output is a function of the observation only.
        c = self.config
        x = torch.zeros((cond.shape[0], c.horizon, c.action_dim), device=cond.device)
        return self.unet(x, torch.zeros(cond.shape[0], device=cond.device, dtype=torch.long), cond)

    def compute_loss(self, action, cond, obs):
        pred = self._predict(cond)
        loss = norm_loss(self.config.loss, pred, action)
        return loss, {"loss": loss.detach()}

    def generate(self, cond, obs, generator):
        return self._predict(cond)
