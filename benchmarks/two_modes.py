"""Mode coverage of every head on the synthetic two-mode problem, across sampling steps.

    .venv/bin/python benchmarks/two_modes.py [--seeds 0 1 2] [--heads vita ...]

Prints a markdown table: for each head, training steps and sampler NFE, the share of samples nearest the
+ mode, the share within RMS 0.15 of either mode, and RMS distances to the nearest mode and to the mean.
"""

from __future__ import annotations

import argparse
import time

import torch

from bridgepolicy.smoke import mode_coverage, train_two_modes

RUNS = [("bridge", 300, "nfe", (1, 2, 5, 10, 20)), ("diffusion", 300, "num_inference_steps", (1, 2, 5, 10)),
        ("flow", 300, "nfe", (1, 2, 4)), ("flow", 2000, "nfe", (1, 2, 4, 10)), ("regression", 300, None, (None,)),
        ("dp", 100, "num_inference_steps", (2, 10)), ("dp", 300, "num_inference_steps", (10,)),
        ("vita", 300, "num_inference_steps", (1, 6, 12)), ("vita", 2000, "num_inference_steps", (6,))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--heads", nargs="+", help="only these heads' runs (default: all)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    print("| head | train steps | seed | NFE | + mode | near a mode | RMS to nearest mode | RMS to mean | train s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for head, steps, knob, values in RUNS:
        if args.heads and head not in args.heads:
            continue
        for seed in args.seeds:
            t0 = time.perf_counter()
            policy, _ = train_two_modes(head, steps, seed=seed)
            train_s = time.perf_counter() - t0
            for v in values:
                if knob:
                    setattr(policy.config, knob, v)
                s = mode_coverage(policy)
                print(
                    f"| {head} | {steps} | {seed} | {v if v else '-'} | {s['frac_plus']:.3f} | {s['frac_near_mode']:.3f} "
                    f"| {s['rms_to_nearest_mode']:.3f} | {s['rms_to_mean']:.3f} | {train_s:.0f} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
