"""BridgePolicy: a UniDB diffusion bridge from the action chunk a_0 to the observation embedding
a_T = z_obs (paper Section 3, Algorithms 1 and 2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from bridgepolicy import unidb
from bridgepolicy.configs import Range
from bridgepolicy.policies.aligned import AlignedConfig, AlignerMixin
from bridgepolicy.policies.base import LOSS_NORMS, Policy, norm_loss


@dataclass
class BridgeConfig(AlignedConfig):
    T: int = 100
    lam: float = 50 / 255  # a standard deviation: steady variance lam**2
    gamma: float = 1e7
    eps: float = 0.005
    nfe: int = 10
    loss: str = "l1"  # L_DB norm: "l1" (paper) or "l2" (paper's ablation)
    # Feed a_T to the U-Net as extra input channels (literal a_theta(a_t, a_T, t)) besides FiLM.
    aT_as_input: bool = False

    CHOICES: ClassVar[dict[str, tuple]] = {**AlignedConfig.CHOICES, "loss": LOSS_NORMS}
    LIMITS: ClassVar[dict[str, Range]] = {
        **AlignedConfig.LIMITS, "T": Range(1), "lam": Range(0, open_low=True), "gamma": Range(0, open_low=True),
        "eps": Range(0, open_low=True), "nfe": Range(1),
    }


class BridgePolicy(AlignerMixin, Policy):
    """The aligner's z_obs is the bridge's far end a_T; sampling starts there (``AlignerMixin`` trains it)."""

    name = "bridge"
    config_class = BridgeConfig

    def __init__(self, config: BridgeConfig):
        c = config
        super().__init__(c, unet_input_dim=2 * c.action_dim if c.aT_as_input else None)
        self.schedule = unidb.UniDBSchedule(T=c.T, lam=c.lam, gamma=c.gamma, eps=c.eps)

    def a_theta(self, a_t: torch.Tensor, aT: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The data-prediction network a_theta(a_t, a_T, t) of paper Eq. 4, (B, H, Da) -> (B, H, Da)."""
        x = torch.cat([a_t, aT], dim=-1) if self.config.aT_as_input else a_t
        return self.unet(x, t, cond)

    def compute_loss(self, action, cond, obs):
        c = self.config
        z_obs = self.observation_prior(obs)  # a_T, (B, H, Da)
        B = action.shape[0]
        t = torch.randint(1, c.T + 1, (B,), device=action.device)
        a_t = unidb.q_sample(action, z_obs, t, torch.randn_like(action), self.schedule)
        a0_hat = self.a_theta(a_t, z_obs, t, cond)
        l_db = norm_loss(c.loss, a0_hat, action)
        return self.with_alignment(l_db, {"loss_db": l_db.detach()}, action, z_obs)

    def generate(self, cond, obs, generator):
        z_obs = self.observation_prior(obs)
        return unidb.sample(lambda a_t, t: self.a_theta(a_t, z_obs, t, cond), z_obs,
                            self.schedule.timesteps(self.config.nfe), generator, self.schedule)
