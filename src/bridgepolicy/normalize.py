"""Per-channel min-max normalisation to [-1, 1], stored as buffers so it travels in the checkpoint.

Channels whose range is under ``MIN_RANGE`` are only centred (DP3's rule), so a constant channel maps
to 0 instead of blowing up. Point clouds are normalised per xyz channel over all points.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

MIN_RANGE = 1e-4


OUTLIER_RATIO = 10.0  # a range this many times wider than where 99.8% of the values lie is set by outliers


def _warn_if_an_outlier_sets_the_range(name: str, x: torch.Tensor) -> None:
    """Warn, naming the channel, when a few extreme values set a channel's min-max range: then the rest of
    the data is squeezed into a sliver of [-1, 1] (a sensor glitch in the demonstrations, say)."""
    if len(x) < 1000:  # too few samples to tell an outlier from the tail
        return
    rows = x[:: max(1, len(x) // 200_000)]
    lo, hi = torch.quantile(rows, torch.tensor([0.001, 0.999]), dim=0)
    full, robust = x.amax(0) - x.amin(0), hi - lo
    for ch in torch.nonzero((robust > MIN_RANGE) & (full > OUTLIER_RATIO * robust)).flatten().tolist():
        warnings.warn(
            f"normalizer.fit: {name!r} channel {ch} spans [{float(x[:, ch].min()):.6g}, {float(x[:, ch].max()):.6g}] "
            f"but 99.8% of its values lie in [{float(lo[ch]):.6g}, {float(hi[ch]):.6g}]: a few extreme values (a "
            "glitch in the data?) set the range that maps to [-1, 1], which squeezes the rest", stacklevel=4)


class MinMaxNormalizer(nn.Module):
    """x_n = (x - mid) * scale, with mid = (max + min) / 2 and scale = 2 / (max - min) (1 if tiny)."""

    def __init__(self, dims: dict[str, int]):
        super().__init__()
        self.names = tuple(dims)
        # Once seen fitted, the buffers are not read back to check again (a read of the device on every
        # call, and a graph break under torch.compile); loading a state dict makes it look again.
        self._known_fitted = False
        for name, d in dims.items():
            self.register_buffer(f"{name}_min", torch.full((d,), float("nan")))
            self.register_buffer(f"{name}_max", torch.full((d,), float("nan")))

    def fit(self, data: dict[str, torch.Tensor]) -> "MinMaxNormalizer":
        """data[name]: (..., d) samples of each channel; every name of the normalizer is required."""
        for name in self.names:
            if name not in data:
                raise KeyError(f"normalizer.fit: missing {name!r}; expected keys {list(self.names)}")
            x = torch.as_tensor(data[name], dtype=torch.float32)
            d = getattr(self, f"{name}_min").shape[0]
            if x.shape[-1] != d:
                raise ValueError(f"normalizer.fit: {name!r} has {x.shape[-1]} channels, expected {d}")
            x = x.reshape(-1, d)
            if not torch.isfinite(x).all():
                raise ValueError(f"normalizer.fit: {name!r} contains NaN or inf")
            _warn_if_an_outlier_sets_the_range(name, x)
            getattr(self, f"{name}_min").copy_(x.amin(0))
            getattr(self, f"{name}_max").copy_(x.amax(0))
        self._known_fitted = False
        return self

    @property
    def fitted(self) -> bool:
        if not self._known_fitted:
            self._known_fitted = all(bool(torch.isfinite(getattr(self, f"{n}_min")).all()) for n in self.names)
        return self._known_fitted

    def _load_from_state_dict(self, *args, **kwargs) -> None:
        self._known_fitted = False
        super()._load_from_state_dict(*args, **kwargs)

    def _mid_scale(self, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.fitted:
            raise RuntimeError("the normalizer is not fitted: call policy.normalizer.fit(stats) before use")
        lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
        rng = hi - lo
        scale = torch.where(rng < MIN_RANGE, torch.ones_like(rng), 2.0 / rng.clamp_min(MIN_RANGE))
        return (hi + lo) / 2, scale

    def normalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        mid, scale = self._mid_scale(name)
        return (x - mid.to(x.dtype)) * scale.to(x.dtype)

    def unnormalize(self, name: str, x: torch.Tensor) -> torch.Tensor:
        mid, scale = self._mid_scale(name)
        return x / scale.to(x.dtype) + mid.to(x.dtype)
