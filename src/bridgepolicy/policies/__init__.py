"""Policy heads over one shared stack. ``make_policy(head, **config)`` and ``load_policy(dir)``.

The ``-aligned`` heads carry BridgePolicy's aligner (paper Table 5: only the head differs)."""

from __future__ import annotations

from typing import Any

from bridgepolicy.configs import from_dict
from bridgepolicy.keys import IMAGE
from bridgepolicy.policies.aligned import (
    AlignedDiffusionConfig, AlignedDiffusionPolicy, AlignedRegressionConfig, AlignedRegressionPolicy,
)
from bridgepolicy.policies.base import NonFiniteActionError, Policy, PolicyConfig, load_policy, policy_types
from bridgepolicy.policies.bridge import BridgeConfig, BridgePolicy
from bridgepolicy.policies.diffusion import DiffusionConfig, DiffusionPolicy
from bridgepolicy.policies.flow import FlowConfig, FlowPolicy
from bridgepolicy.policies.image_diffusion import ImageDiffusionConfig, ImageDiffusionPolicy
from bridgepolicy.policies.regression import RegressionConfig, RegressionPolicy
from bridgepolicy.policies.vita import VitaConfig, VitaPolicy

POLICIES: dict[str, type[Policy]] = {
    cls.name: cls for cls in (BridgePolicy, DiffusionPolicy, FlowPolicy, RegressionPolicy, AlignedDiffusionPolicy,
                              AlignedRegressionPolicy, VitaPolicy, ImageDiffusionPolicy)
}


def make_config(head: str, **overrides: Any) -> PolicyConfig:
    """The config of ``head`` with overrides (nested configs as dicts, a U-Net preset by name)."""
    if head not in POLICIES:
        raise ValueError(f"unknown policy head {head!r}; expected one of {sorted(POLICIES)}")
    return from_dict(POLICIES[head].config_class, overrides)


def reads_images(head: str) -> bool:
    """Whether ``head`` reads RGB images (``observation.image``); False for an unknown head (its error comes later)."""
    return IMAGE in getattr(POLICIES.get(head), "observation_keys", ())


def make_policy(head: str, config: PolicyConfig | None = None, **overrides: Any) -> Policy:
    if config is None:
        config = make_config(head, **overrides)
    elif overrides:
        raise TypeError("pass either a config or overrides, not both")
    return POLICIES[head](config)


__all__ = [
    "AlignedDiffusionConfig", "AlignedDiffusionPolicy", "AlignedRegressionConfig", "AlignedRegressionPolicy",
    "POLICIES", "Policy", "PolicyConfig", "BridgeConfig", "BridgePolicy", "DiffusionConfig", "DiffusionPolicy",
    "FlowConfig", "FlowPolicy", "ImageDiffusionConfig", "ImageDiffusionPolicy", "NonFiniteActionError",
    "RegressionConfig", "RegressionPolicy", "VitaConfig", "VitaPolicy",
    "load_policy",
    "make_config",
    "make_policy", "policy_types", "reads_images",
]
