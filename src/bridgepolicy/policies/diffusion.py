"""DP3's head: DDIM diffusion from Gaussian noise, predicting the clean sample, MSE loss (``loss="l1"``: mean
absolute error, the matching knob of the bridge's L1/L2 ablation).

Uses the schedulers of ``diffusers``; DP3's configuration is the default.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import ClassVar

import torch
from diffusers import DDIMScheduler

from bridgepolicy.configs import Range
from bridgepolicy.policies.base import LOSS_NORMS, Policy, PolicyConfig, norm_loss


@dataclass
class DiffusionConfig(PolicyConfig):
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prediction_type: str = "sample"
    loss: str = "l2"  # of the prediction against its target: "l2" (DP3's MSE) or "l1"

    CHOICES: ClassVar[dict[str, tuple]] = {**PolicyConfig.CHOICES, "loss": LOSS_NORMS}
    LIMITS: ClassVar[dict[str, Range]] = {**PolicyConfig.LIMITS, "num_train_timesteps": Range(1),
                                          "num_inference_steps": Range(1)}


class DiffusionPolicy(Policy):
    name = "diffusion"
    config_class = DiffusionConfig

    def __init__(self, config: DiffusionConfig):
        super().__init__(config)
        self.noise_scheduler = DDIMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            prediction_type=config.prediction_type,
            set_alpha_to_one=True,
            steps_offset=0,
        )

    def compute_loss(self, action, cond, obs):
        noise = torch.randn_like(action)
        t = torch.randint(0, self.config.num_train_timesteps, (action.shape[0],), device=action.device)
        noisy = self.noise_scheduler.add_noise(action, noise, t)
        pred = self.unet(noisy, t, cond)
        target = {"sample": action, "epsilon": noise}.get(self.config.prediction_type)
        if target is None:
            target = self.noise_scheduler.get_velocity(action, noise, t)
        loss = norm_loss(self.config.loss, pred, target)
        return loss, {"loss": loss.detach()}

    def generate(self, cond, obs, generator):
        c = self.config
        scheduler = copy.copy(self.noise_scheduler)  # set_timesteps mutates the scheduler
        scheduler.set_timesteps(c.num_inference_steps)
        x = torch.randn((cond.shape[0], c.horizon, c.action_dim), generator=generator, device=cond.device)
        for t in scheduler.timesteps:
            out = self.unet(x, t.to(cond.device).expand(x.shape[0]), cond)
            x = scheduler.step(out, t, x, generator=generator).prev_sample
        return x
