"""bfloat16 autocast on CPUs with and without bfloat16 units.

Under ``torch.autocast(dtype=torch.bfloat16)`` a matrix product or a convolution takes bf16 inputs, sums their
products in float32 and rounds its output to bf16. A CPU with AVX512-BF16 or AMX does that in hardware; on one
without them, PyTorch's bf16 kernels for it run several times slower than its float32 ones (docs/performance.md).
The same arithmetic is there at float32 speed: a bf16 number is exact in float32 and so is the product of two of
them (8 + 8 significant bits fit in float32's 24), so a float32 kernel on the upcast inputs sums the same exact
products in float32, and rounding its output to bf16 gives the result autocast stands for, up to the order of
the sums (which differs between any two kernels or CPUs; PyTorch's own bf16 transposed convolution strays further
on an AVX2 CPU, docs/performance.md). ``bf16_products`` routes autocast's products through float32 kernels that
way where the CPU lacks the units; everything else autocast does (which ops run in bf16, what is cast where) is
unchanged.
"""

from __future__ import annotations

import collections
import contextlib
import functools
from typing import Any

import torch
from torch.utils import _pytree as pytree
from torch.utils._python_dispatch import TorchDispatchMode

_aten = torch.ops.aten
PRODUCTS = frozenset({_aten.mm.default, _aten.addmm.default, _aten.bmm.default, _aten.baddbmm.default,
                      _aten.convolution.default, _aten.convolution_backward.default})
"""The operators that autocast runs in bf16 and that reach the CPU as products: a linear layer's forward and
backward are ``mm`` and ``addmm`` (``bmm`` and ``baddbmm`` with a batch), a convolution's are ``convolution``
and ``convolution_backward``."""


@functools.cache
def cpu_has_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AVX512-BF16 or AMX); asked once (every training step asks)."""
    return torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()


def lacks_bf16_units(device_type: str) -> bool:
    """Whether bf16 autocast on ``device_type`` runs on a CPU without bf16 units."""
    return device_type == "cpu" and not cpu_has_bf16()


def _floats(tree: Any) -> list[torch.Tensor]:
    return [t for t in pytree.tree_leaves(tree) if isinstance(t, torch.Tensor) and t.is_floating_point()]


def _to(dtype: torch.dtype, tree: Any) -> Any:
    return pytree.tree_map(lambda t: t.to(dtype) if isinstance(t, torch.Tensor) and t.is_floating_point() else t,
                           tree)


class Float32Products(TorchDispatchMode):
    """Inside it, a product (``PRODUCTS``) whose floating-point tensors are all bf16 on the CPU runs as the float32
    kernel on them upcast, its output rounded back to bf16; every other call runs as it would. It sits below
    autograd, so it sees the backward pass's products too: enter it around the forward and the backward.
    ``routed`` counts the calls it routed, by operator."""

    def __init__(self) -> None:
        super().__init__()
        self.routed: collections.Counter[str] = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in PRODUCTS:
            floats = _floats((args, kwargs))
            if floats and all(t.dtype == torch.bfloat16 and t.device.type == "cpu" for t in floats):
                self.routed[str(func)] += 1
                return _to(torch.bfloat16, func(*_to(torch.float32, args), **_to(torch.float32, kwargs)))
        return func(*args, **kwargs)


def bf16_products(device_type: str, enabled: bool = True) -> contextlib.AbstractContextManager:
    """What to run a bf16-autocast forward and its backward inside: ``Float32Products`` on a CPU without bf16 units
    (when ``enabled``), else nothing."""
    if enabled and lacks_bf16_units(device_type):
        return Float32Products()
    return contextlib.nullcontext()


def bf16_emulated(precision: str, device_type: str) -> bool:
    """Whether a run at ``precision`` on ``device_type`` would autocast to bfloat16 on a CPU without bf16 units."""
    return precision != "fp32" and lacks_bf16_units(device_type)
