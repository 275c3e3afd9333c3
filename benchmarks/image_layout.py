"""DP's ResNet-18 (GroupNorm) in NCHW against channels-last memory layout, at the shape of a cpu8 training step.

    .venv/bin/python benchmarks/image_layout.py [--reps 14] [--threads 2] [--batch 64]

One ResNet and a copy of it in channels-last, the same weights and input (batch x 2 observation steps of DP's
76 x 76 crops); their training steps (forward, backward, AdamW) alternate (``performance.timed_alternately``), so
that a machine whose speed drifts (a shared virtual machine's does) slows both alike. Prints the median seconds of
each, the median of the paired ratios, every step's time, and one inference of a batch of 2 (one observation) in
each layout.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
from pathlib import Path

import torch

from bridgepolicy.networks.images import ResNet

sys.path.insert(0, str(Path(__file__).parent))
from performance import timed, timed_alternately  # noqa: E402


def train_step(net: torch.nn.Module, opt: torch.optim.Optimizer, x: torch.Tensor) -> None:
    opt.zero_grad()
    net(x).square().mean().backward()
    opt.step()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=14)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    layouts = {"NCHW": torch.contiguous_format, "channels-last": torch.channels_last}
    base = ResNet()
    nets = {name: copy.deepcopy(base).to(memory_format=f) for name, f in layouts.items()}
    x, one = torch.randn(2 * args.batch, 3, 76, 76), torch.randn(2, 3, 76, 76)
    inputs = {name: x.contiguous(memory_format=f) for name, f in layouts.items()}
    opts = {name: torch.optim.AdamW(net.parameters()) for name, net in nets.items()}
    times = timed_alternately({n: (lambda n=n: train_step(nets[n], opts[n], inputs[n])) for n in layouts}, args.reps)
    a, b = times["NCHW"], times["channels-last"]
    print(f"{torch.get_num_threads()} threads, batch {args.batch} (x 2 observation steps), {args.reps} steps each")
    print(f"training step: NCHW {statistics.median(a):.3f} s, channels-last {statistics.median(b):.3f} s, "
          f"median ratio channels-last / NCHW {statistics.median(q / p for p, q in zip(a, b)):.3f}")
    for name, ts in times.items():
        print(f"  {name}: " + " ".join(f"{t:.2f}" for t in ts))
    with torch.no_grad():
        ms = {n: 1e3 * timed(lambda n=n, f=f: nets[n].eval()(one.contiguous(memory_format=f)), 10)
              for n, f in layouts.items()}
    print(f"inference of one observation: NCHW {ms['NCHW']:.1f} ms, channels-last {ms['channels-last']:.1f} ms")


if __name__ == "__main__":
    main()
