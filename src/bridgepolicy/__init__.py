"""BridgePolicy: visuomotor policy learning with diffusion bridges, and its baselines on one stack."""

__version__ = "0.1.0"
