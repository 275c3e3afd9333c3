"""bf16 autocast's products through float32 kernels on CPUs without bfloat16 units (bridgepolicy.bf16)."""

import pytest
import torch
import torch.nn.functional as F

import bridgepolicy.bf16 as bf16_module
from bridgepolicy.bf16 import Float32Products
from bridgepolicy.train import training_step

from conftest import make_batch, small_policy


def bf16_ulp(x: torch.Tensor) -> torch.Tensor:
    """The spacing of bfloat16 numbers at each of x's values (8 significant bits)."""
    _, exponent = torch.frexp(x.double())
    return torch.pow(2.0, exponent.double() - 8)


PRODUCTS = {
    "linear": (lambda x, w, b: F.linear(x, w, b), (96, 80), (48, 80), (48,)),
    "conv1d": (lambda x, w, b: F.conv1d(x, w, b, padding=2), (8, 32, 24), (40, 32, 5), (40,)),
    "conv_transpose1d": (lambda x, w, b: F.conv_transpose1d(x, w, b, stride=2, padding=1), (8, 32, 24), (32, 16, 4),
                         (16,)),
}


@pytest.mark.parametrize("name", list(PRODUCTS))
def test_float32_kernels_give_autocasts_arithmetic_to_the_last_rounding(name):
    """Forward and backward of a bf16 product inside Float32Products against float64 on the same bf16 numbers,
    rounded to bf16: what 'bf16 inputs, float32 sums, bf16 output' should give, but for the sums' order."""
    fn, *shapes = PRODUCTS[name]
    g = torch.Generator().manual_seed(0)
    leaves = [torch.randn(s, generator=g).to(torch.bfloat16).requires_grad_() for s in shapes]
    mode = Float32Products()
    with mode:
        out = fn(*leaves)
        grad_out = torch.randn(out.shape, generator=g).to(torch.bfloat16)
        grads = torch.autograd.grad(out, leaves, grad_out)
    exact = [t.detach().double().requires_grad_() for t in leaves]
    out64 = fn(*exact)
    want = [out64, *torch.autograd.grad(out64, exact, grad_out.double())]
    for label, got, ref in zip(("output", "input grad", "weight grad", "bias grad"), (out, *grads), want):
        assert got.dtype == torch.bfloat16, label
        ref = ref.to(torch.bfloat16)
        off = (got.double() - ref.double()).abs()
        assert (off <= bf16_ulp(ref)).all(), (label, (off / bf16_ulp(ref)).max().item())  # never past one rounding
        assert (off == 0).float().mean() > 0.99, (label, (off == 0).float().mean().item())
    routed = sum(mode.routed.values())  # forward and backward each went through a float32 kernel
    assert routed >= 2 and set(mode.routed) <= {str(op) for op in bf16_module.PRODUCTS}, mode.routed


def test_float32_products_leave_every_other_call_as_it_was():
    x, w = torch.randn(6, 5), torch.randn(4, 5)
    mode = Float32Products()
    with mode:
        y = F.linear(x, w)  # float32: not routed
        z = F.linear(x.double(), w.double())  # float64: not routed
        s = torch.softmax(x.to(torch.bfloat16), -1)  # bf16, not a product: not routed
    assert y.dtype == torch.float32 and z.dtype == torch.float64 and s.dtype == torch.bfloat16
    assert torch.equal(y, F.linear(x, w)) and torch.equal(s, torch.softmax(x.to(torch.bfloat16), -1))
    assert not mode.routed


@pytest.mark.parametrize("units", [False, True])
def test_a_bf16_training_step_routes_its_products_only_on_a_cpu_without_bf16_units(units, monkeypatch):
    seen = []

    class Spy(Float32Products):
        def __init__(self):
            super().__init__()
            seen.append(self)

    monkeypatch.setattr(bf16_module, "cpu_has_bf16", lambda: units)
    monkeypatch.setattr(bf16_module, "Float32Products", Spy)
    policy = small_policy("bridge")
    policy.unet.autocast = False  # the fast path: the U-Net in float32
    policy.train()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    before = [p.detach().clone() for p in policy.parameters()]
    metrics = training_step(policy, make_batch(B=8), opt, bf16=True)
    assert torch.isfinite(metrics["loss"])
    assert any(not torch.equal(a, b) for a, b in zip(before, policy.parameters()))
    if units:
        assert not seen  # the hardware's own bf16 kernels
    else:
        # the encoders' and the aligner's linear layers, forward (addmm) and backward (mm)
        assert len(seen) == 1 and seen[0].routed["aten.addmm.default"] > 0 and seen[0].routed["aten.mm.default"] > 0
    training_step(policy, make_batch(B=8), opt, bf16=False)  # float32 is never routed
    assert len(seen) == (0 if units else 1)
