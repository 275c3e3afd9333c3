"""What one training step and one inference cost per head, on cpu8's protocol (float32, two threads, batch 64,
the `cpu` preset, 256 points; DP on 84 x 84 images): the cost of a cpu8 cell is 2000 such steps plus its
evaluations.

    .venv/bin/python benchmarks/head_cost.py [--heads bridge diffusion dp vita] [--steps 12] [--threads 2]
    .venv/bin/python benchmarks/head_cost.py --heads bridge diffusion --threads 1 --precisions fp32 fast

Prints a markdown table: parameters, the median seconds of a training step (forward, backward, AdamW) and
the median milliseconds of one chunk for one observation (``predict_action_chunk``), each over ``--steps``
repetitions after two warm-up ones. ``--precisions`` times the training step on each path: ``fp32`` (cpu8's)
and ``fast`` (the new suites': bf16 autocast but for the U-Net, AdamW's fused kernel), each row naming the
CPU and whether it multiplies bfloat16 in hardware, on which the fast path's gain depends.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from bridgepolicy.keys import ACTION, IMAGE, POINT_CLOUD, STATE
from bridgepolicy.bench import cpu_model
from bridgepolicy.policies import make_policy
from bridgepolicy.bf16 import cpu_has_bf16
from bridgepolicy.train import training_step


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
    ap.add_argument("--precisions", nargs="+", choices=["fp32", "fast"],
                    help="time the training step on these paths (a column each) instead of the default table")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    train_batch = batch(args.batch, args.points, 84)
    one = {k: v[:1] for k, v in batch(1, args.points, 84, seed=1).items() if k != ACTION}
    if args.precisions:
        print(f"CPU: {cpu_model()} ({torch.backends.cpu.get_cpu_capability()}; bfloat16 units: "
              f"{'yes' if cpu_has_bf16() else 'no'}), {args.threads} thread(s), batch {args.batch}\n")
        print("| head | " + " | ".join(f"train step, {p} (s)" for p in args.precisions)
              + (" | fast / fp32 |" if len(args.precisions) == 2 else " |"))
        print("|---" * (len(args.precisions) + 1 + (len(args.precisions) == 2)) + "|")
    else:
        print(f"| head | parameters | train step (s, batch {args.batch}) | one chunk (ms, batch 1) |")
        print("|---|---|---|---|")
    for head in args.heads:
        if args.precisions:
            times = [path_step_seconds(head, args, train_batch, p) for p in args.precisions]
            ratio = f" | {times[1] / times[0]:.2f}x" if len(times) == 2 else ""
            print(f"| {head} | " + " | ".join(f"{t:.3f}" for t in times) + ratio + " |", flush=True)
            continue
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


def path_step_seconds(head: str, args: argparse.Namespace, train_batch: dict[str, torch.Tensor], path: str) -> float:
    """The median seconds of the training loop's own step (``train.training_step``) on one path."""
    fast = path == "fast"
    torch.manual_seed(0)
    policy = make_policy(head, n_points=args.points)
    policy.fit_normalizer(batch(256, args.points, 84, seed=2))
    if policy.unet is not None:
        policy.unet.autocast = not fast  # bf16-encoders: the U-Net stays float32, as train() sets it
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, **({"fused": True} if fast else {}))
    policy.train()
    return timed(lambda: training_step(policy, train_batch, opt, bf16=fast), args.steps)


if __name__ == "__main__":
    main()
