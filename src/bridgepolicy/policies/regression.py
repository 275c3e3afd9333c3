"""Regression head: the same encoder and U-Net predict the chunk directly (paper Table 5)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F

from bridgepolicy.policies.base import Policy, PolicyConfig


@dataclass
class RegressionConfig(PolicyConfig):
    loss: str = "l2"  # "l1" or "l2"

    CHOICES: ClassVar[dict[str, tuple]] = {**PolicyConfig.CHOICES, "loss": ("l1", "l2")}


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
        loss = F.l1_loss(pred, action) if self.config.loss == "l1" else F.mse_loss(pred, action)
        return loss, {"loss": loss.detach()}

    def generate(self, cond, obs, generator):
        return self._predict(cond)
