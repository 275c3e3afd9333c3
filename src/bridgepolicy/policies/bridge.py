"""BridgePolicy: a UniDB diffusion bridge from the action chunk a_0 to the observation embedding
a_T = z_obs (paper Section 3, Algorithms 1 and 2)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import torch
import torch.nn.functional as F

from bridgepolicy import unidb
from bridgepolicy.networks.aligner import AlignerConfig, SemanticAligner, alignment_loss
from bridgepolicy.configs import Range
from bridgepolicy.policies.base import Policy, PolicyConfig


@dataclass
class BridgeConfig(PolicyConfig):
    T: int = 100
    lam: float = 50 / 255  # a standard deviation: steady variance lam**2
    gamma: float = 1e7
    eps: float = 0.005
    nfe: int = 10
    loss: str = "l1"  # L_DB norm: "l1" (paper) or "l2" (paper's ablation)
    alpha: float = 1.0  # weight of L_align
    clip_tau: float = 1.0
    # Fraction of training after which the aligner is frozen (the paper: 50 of 3000 epochs).
    freeze_aligner_at: float = 50 / 3000
    # Feed a_T to the U-Net as extra input channels (literal a_theta(a_t, a_T, t)) besides FiLM.
    aT_as_input: bool = False
    aligner: AlignerConfig = field(default_factory=AlignerConfig)

    CHOICES: ClassVar[dict[str, tuple]] = {**PolicyConfig.CHOICES, "loss": ("l1", "l2")}
    LIMITS: ClassVar[dict[str, Range]] = {
        **PolicyConfig.LIMITS, "T": Range(1), "lam": Range(0, open_low=True), "gamma": Range(0, open_low=True),
        "eps": Range(0, open_low=True), "nfe": Range(1), "alpha": Range(0), "clip_tau": Range(0, open_low=True),
        "freeze_aligner_at": Range(0, 1),
    }


class BridgePolicy(Policy):
    name = "bridge"
    config_class = BridgeConfig

    def __init__(self, config: BridgeConfig):
        c = config
        super().__init__(c, unet_input_dim=2 * c.action_dim if c.aT_as_input else None)
        self.schedule = unidb.UniDBSchedule(T=c.T, lam=c.lam, gamma=c.gamma, eps=c.eps)
        self.aligner = SemanticAligner(
            c.state_dim, c.point_channels, c.n_obs_steps, c.horizon, c.action_dim, c.aligner
        )
        self.aligner_frozen = False

    def on_train_step(self, step: int, total_steps: int) -> None:
        frozen = step >= self.config.freeze_aligner_at * total_steps
        if frozen != self.aligner_frozen:
            self.aligner.requires_grad_(not frozen)
            self.aligner_frozen = frozen

    def a_theta(self, a_t: torch.Tensor, aT: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The data-prediction network a_theta(a_t, a_T, t) of paper Eq. 4, (B, H, Da) -> (B, H, Da)."""
        x = torch.cat([a_t, aT], dim=-1) if self.config.aT_as_input else a_t
        return self.unet(x, t, cond)

    def compute_loss(self, action, cond, obs):
        c = self.config
        z_obs = self.aligner(obs["point_cloud"], obs["state"])  # a_T, (B, H, Da); not detached
        B = action.shape[0]
        t = torch.randint(1, c.T + 1, (B,), device=action.device)
        a_t = unidb.q_sample(action, z_obs, t, torch.randn_like(action), self.schedule)
        a0_hat = self.a_theta(a_t, z_obs, t, cond)
        l_db = F.l1_loss(a0_hat, action) if c.loss == "l1" else F.mse_loss(a0_hat, action)
        metrics = {"loss_db": l_db.detach()}
        loss = l_db
        if not self.aligner_frozen and c.alpha > 0:
            l_align = alignment_loss(action, z_obs, c.clip_tau)
            loss = loss + c.alpha * l_align
            metrics["loss_align"] = l_align.detach()
        metrics["loss"] = loss.detach()
        return loss, metrics

    def generate(self, cond, obs, generator):
        z_obs = self.aligner(obs["point_cloud"], obs["state"])
        return unidb.sample(lambda a_t, t: self.a_theta(a_t, z_obs, t, cond), z_obs,
                            self.schedule.timesteps(self.config.nfe), generator, self.schedule)
