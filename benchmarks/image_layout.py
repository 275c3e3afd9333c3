"""DP's ResNet-18 (GroupNorm) in NCHW against channels-last memory layout, at the shape of a cpu8 training step.

    .venv/bin/python benchmarks/image_layout.py [--reps 14] [--threads 2] [--batch 64]

One ResNet and a copy of it in channels-last, the same weights and input (batch x 2 observation steps of DP's
76 x 76 crops); their training steps (forward, backward, AdamW) alternate, the first of each pair switching
every repetition, so that a machine whose speed drifts (a shared virtual machine's does) slows both alike.
Prints the median seconds of each, the median of the paired ratios, every step's time, and one inference of
a batch of 2 (one observation) in each layout.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

from bridgepolicy.networks.images import ResNet


def train_step(net: torch.nn.Module, opt: torch.optim.Optimizer, x: torch.Tensor) -> float:
    t0 = time.perf_counter()
    opt.zero_grad()
    net(x).square().mean().backward()
    opt.step()
    return time.perf_counter() - t0


def inference(net: torch.nn.Module, x: torch.Tensor, reps: int) -> float:
    with torch.no_grad():
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            net(x)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=14)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    nchw = ResNet()
    nhwc = copy.deepcopy(nchw).to(memory_format=torch.channels_last)
    x = torch.randn(2 * args.batch, 3, 76, 76)
    x_nhwc = x.contiguous(memory_format=torch.channels_last)
    runs = {"NCHW": (nchw, torch.optim.AdamW(nchw.parameters()), x),
            "channels-last": (nhwc, torch.optim.AdamW(nhwc.parameters()), x_nhwc)}
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(2):  # warm-up
        for net, opt, inp in runs.values():
            train_step(net, opt, inp)
    for i in range(args.reps):
        for name in (list(runs) if i % 2 == 0 else list(runs)[::-1]):
            times[name].append(train_step(*runs[name]))
    a, b = times["NCHW"], times["channels-last"]
    print(f"{torch.get_num_threads()} threads, batch {args.batch} (x 2 observation steps), {args.reps} steps each")
    print(f"training step: NCHW {statistics.median(a):.3f} s, channels-last {statistics.median(b):.3f} s, "
          f"median ratio channels-last / NCHW {statistics.median(q / p for p, q in zip(a, b)):.3f}")
    for name, ts in times.items():
        print(f"  {name}: " + " ".join(f"{t:.2f}" for t in ts))
    one = torch.randn(2, 3, 76, 76)
    nchw.eval(), nhwc.eval()
    print(f"inference of one observation: NCHW {inference(nchw, one, 10) * 1e3:.1f} ms, channels-last "
          f"{inference(nhwc, one.contiguous(memory_format=torch.channels_last), 10) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
