"""What one training step and one inference cost per head, on cpu8's protocol (float32, two threads, batch 64,
the `cpu` preset, 256 points; DP on 84 x 84 images): the cost of a cpu8 cell is 2000 such steps plus its
evaluations.

    .venv/bin/python benchmarks/head_cost.py [--heads bridge diffusion dp vita] [--steps 12] [--threads 2]

Prints a markdown table: parameters, the median seconds of a training step (forward, backward, AdamW) and
the median milliseconds of one chunk for one observation (``predict_action_chunk``), each over ``--steps``
repetitions after two warm-up ones.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from bridgepolicy.keys import ACTION, IMAGE, POINT_CLOUD, STATE
from bridgepolicy.policies import make_policy


def batch(B: int, points: int, image: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {STATE: torch.randn(B, 2, 9, generator=g), POINT_CLOUD: torch.randn(B, 2, points, 3, generator=g),
            IMAGE: torch.randint(0, 256, (B, 2, image, image, 3), generator=g, dtype=torch.uint8),
            ACTION: torch.randn(B, 8, 4, generator=g)}


def timed(fn, reps: int) -> float:
    for _ in range(2):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--heads", nargs="+", default=["bridge", "diffusion", "flow", "dp", "vita"])
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--points", type=int, default=256)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    train_batch = batch(args.batch, args.points, 84)
    one = {k: v[:1] for k, v in batch(1, args.points, 84, seed=1).items() if k != ACTION}
    print(f"| head | parameters | train step (s, batch {args.batch}) | one chunk (ms, batch 1) |")
    print("|---|---|---|---|")
    for head in args.heads:
        torch.manual_seed(0)
        policy = make_policy(head, n_points=args.points)
        policy.fit_normalizer(batch(256, args.points, 84, seed=2))
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

        def step() -> None:
            loss, _ = policy(train_batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        policy.train()
        train_s = timed(step, args.steps)
        policy.eval()
        infer_ms = 1e3 * timed(lambda: policy.predict_action_chunk(one, torch.Generator().manual_seed(0)), args.steps)
        print(f"| {head} | {policy.num_parameters():,} | {train_s:.3f} | {infer_ms:.1f} |", flush=True)


if __name__ == "__main__":
    main()
