"""FlowPolicy's head: consistency flow matching from Gaussian noise, sampled in one step."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from bridgepolicy.consistency_fm import consistency_fm_loss, sample_euler
from bridgepolicy.configs import Range
from bridgepolicy.policies.base import Policy, PolicyConfig


@dataclass
class FlowConfig(PolicyConfig):
    eps: float = 1e-2  # t ~ U(eps, 1)
    delta: float = 1e-2
    num_segments: int = 2
    alpha: float = 1e-5  # weight of the velocity-consistency term
    nfe: int = 1
    target_grad: bool = False  # True: gradient through the r-branch, as in FlowPolicy's code
    # f_r is the straight path's point (not the network's extrapolation) where r >= boundary: 1 (FlowPolicy's
    # default) anchors only at the data, 0 everywhere, which makes the loss segment-wise flow matching
    boundary: float = 1.0
    time_scale: float = 100.0  # t in [0, 1] is embedded as t * time_scale, like the other heads' steps
    # what the U-Net outputs: "velocity" v (FlowPolicy), or "sample", the clean chunk a_hat, with
    # v = (a_hat - x_t) / (1 - t) (t clamped to 1 - eps): the same loss and sampler, another parameterisation
    prediction: str = "velocity"

    LIMITS: ClassVar[dict[str, Range]] = {**PolicyConfig.LIMITS, "eps": Range(0, 1, open_high=True),
                                          "delta": Range(0, open_low=True), "num_segments": Range(1),
                                          "alpha": Range(0), "nfe": Range(1), "boundary": Range(0, 1)}
    CHOICES: ClassVar[dict[str, tuple]] = {**PolicyConfig.CHOICES, "prediction": ("velocity", "sample")}


class FlowPolicy(Policy):
    name = "flow"
    config_class = FlowConfig

    def _velocity(self, cond: torch.Tensor):
        c = self.config
        if c.prediction == "velocity":
            return lambda x, t: self.unet(x, t * c.time_scale, cond)
        return lambda x, t: (self.unet(x, t * c.time_scale, cond) - x) / (1 - t).clamp(min=c.eps).view(-1, 1, 1)

    def compute_loss(self, action, cond, obs):
        c = self.config
        B = action.shape[0]
        t = torch.rand(B, device=action.device) * (1 - c.eps) + c.eps
        loss = consistency_fm_loss(self._velocity(cond), action, torch.randn_like(action), t, c.delta, c.num_segments,
                                   c.alpha, c.target_grad, c.boundary)
        return loss, {"loss": loss.detach()}

    def generate(self, cond, obs, generator):
        c = self.config
        noise = torch.randn((cond.shape[0], c.horizon, c.action_dim), generator=generator, device=cond.device)
        return sample_euler(self._velocity(cond), noise, c.nfe)
