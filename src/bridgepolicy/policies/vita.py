"""VITA's head (Gao et al., 2025, ucd-dare/VITA): flow matching from the observation's latent to the latent of
an action autoencoder, then decoding. Like BridgePolicy it starts generation from the observation, not from
noise; unlike it, the path runs in a learned latent space and the sampler is deterministic.

    z_obs = Linear(encoder(cloud, state))                         (B, D)   VITA's vision latent
    z_act = E(action)                                             (B, D)   the action autoencoder's latent
    L = |v(x_t, t) - (z_act' - z_obs)|^2                         flow matching, z_act' OT-paired to z_obs
      + w_FLC |z_hat - z_act|^2                                   z_hat = Euler(v, z_obs, steps), with gradient
      + w_FLD |D(z_hat) - action|_1 + w_AE |D(z_act) - action|_1

Sampling: action = D(Euler(v, z_obs, steps)). The shared observation encoder stands in for VITA's ResNet and
the width follows the U-Net preset (``width``); the U-Net itself is not built. Where this departs from
VITA's code: docs/heads.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from bridgepolicy.configs import Range
from bridgepolicy.consistency_fm import sample_euler
from bridgepolicy.flow_matching import cfm_loss, ot_permutation
from bridgepolicy.networks.vita import ActionDecoder, ActionEncoder, FlowNet
from bridgepolicy.policies.base import LOSS_NORMS, Policy, PolicyConfig, norm_loss


@dataclass
class VitaConfig(PolicyConfig):
    width: int | None = None
    """D: the latent size and the width of every VITA network (VITA: 512). None: the width of the U-Net
    preset's widest level, at most VITA's 512 (cpu 256, simple 384, paper 512): at `cpu` VITA then has
    5.0 M parameters beside the U-Net heads' 5.4 M (docs/heads.md says why not the first width)."""
    flow_layers: int = 4
    """The flow network's modulated residual blocks."""
    mlp_ratio: float = 4.0
    """The hidden size of each block's MLP, as a multiple of D."""
    ae_layers: int = 4
    """The action encoder's strided convolutions and the decoder's MLP blocks."""
    num_inference_steps: int = 6
    """Euler steps from z_obs to the action latent, in sampling and in the FLC / FLD losses."""
    ot_pairing: bool = True
    """Pair the batch's observation and action latents by exact minibatch optimal transport for the flow
    loss (VITA's "exact" flow matcher); False keeps each observation with its own action."""
    consistency_weight: float = 1.0
    """w_FLC: the sampled latent against the encoded action (MSE)."""
    decode_weight: float = 0.5
    """w_FLD: the decoded sampled latent against the action chunk."""
    recon_weight: float = 0.5
    """w_AE: the autoencoder's reconstruction of the action chunk."""
    recon_loss: str = "l1"
    """The loss of the two reconstruction terms: "l1" (VITA's choice) or "l2"."""

    CHOICES: ClassVar[dict[str, tuple]] = {**PolicyConfig.CHOICES, "recon_loss": LOSS_NORMS}
    LIMITS: ClassVar[dict[str, Range]] = {
        **PolicyConfig.LIMITS, "width": Range(4), "flow_layers": Range(1), "mlp_ratio": Range(0, open_low=True),
        "ae_layers": Range(1), "num_inference_steps": Range(1), "consistency_weight": Range(0),
        "decode_weight": Range(0), "recon_weight": Range(0),
    }

    @property
    def latent_dim(self) -> int:
        return self.width if self.width is not None else min(512, self.unet.down_dims[-1])


class VitaPolicy(Policy):
    name = "vita"
    config_class = VitaConfig
    uses_unet = False

    def __init__(self, config: VitaConfig):
        super().__init__(config)
        c, D = config, config.latent_dim
        self.obs_to_latent = nn.Linear(self.encoder.out_dim, D)
        self.action_encoder = ActionEncoder(c.horizon, c.action_dim, D, hidden=D, layers=c.ae_layers)
        self.action_decoder = ActionDecoder(c.horizon, c.action_dim, D, hidden=D, layers=c.ae_layers)
        # the time embedding: half of D, even (VITA: 256 for D = 512)
        self.flow_net = FlowNet(D, hidden=D, layers=c.flow_layers, mlp_ratio=c.mlp_ratio, time_dim=max(4, 2 * (D // 4)))

    def _recon(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return norm_loss(self.config.recon_loss, pred, target)

    def compute_loss(self, action, cond, obs):
        c = self.config
        z_obs = self.obs_to_latent(cond)  # (B, D)
        z_act = self.action_encoder(action)  # (B, D)
        target = z_act[ot_permutation(z_obs, z_act)] if c.ot_pairing else z_act
        t = torch.rand(action.shape[0], device=action.device)
        l_flow = cfm_loss(self.flow_net, z_obs, target, t)
        z_hat = sample_euler(self.flow_net, z_obs, c.num_inference_steps)
        l_flc = F.mse_loss(z_hat, z_act)
        l_fld = self._recon(self.action_decoder(z_hat), action)
        l_ae = self._recon(self.action_decoder(z_act), action)
        loss = l_flow + c.consistency_weight * l_flc + c.decode_weight * l_fld + c.recon_weight * l_ae
        return loss, {"loss": loss.detach(), "loss_flow": l_flow.detach(), "loss_flc": l_flc.detach(),
                      "loss_fld": l_fld.detach(), "loss_ae": l_ae.detach()}

    def generate(self, cond, obs, generator):
        z = sample_euler(self.flow_net, self.obs_to_latent(cond), self.config.num_inference_steps)
        return self.action_decoder(z)
