"""The ``bridgepolicy`` command line. Each subcommand is a thin wrapper over the Python API."""

from __future__ import annotations

import argparse
import json
import sys


def _smoke(args: argparse.Namespace) -> int:
    from bridgepolicy.smoke import run_smoke

    heads = ["bridge", "diffusion", "flow", "regression"] if args.head == "all" else [args.head]
    for head in heads:
        print(f"smoke: training {head!r} on the synthetic two-mode problem for {args.steps} steps ...", flush=True)
        result = run_smoke(head, args.steps, args.out, args.seed)
        print(json.dumps(result))
        if not result["reload_identical"]:
            print(f"smoke: the reloaded {head!r} checkpoint predicts different actions", file=sys.stderr)
            return 1
    return 0


def _info(args: argparse.Namespace) -> int:
    from bridgepolicy.networks.unet import UNET_PRESETS
    from bridgepolicy.policies import POLICIES, make_policy

    print("parameters (state_dim 9, action_dim 4, horizon 8, n_obs_steps 2, 512 points)")
    print(f"{'head':<12}{'unet':<8}{'total':>14}{'unet':>14}{'encoder':>12}{'aligner':>10}")
    for preset in UNET_PRESETS:
        for head in POLICIES:
            p = make_policy(head, unet=preset)
            aligner = p.num_parameters(p.aligner) if hasattr(p, "aligner") else 0
            print(
                f"{head:<12}{preset:<8}{p.num_parameters():>14,}{p.num_parameters(p.unet):>14,}"
                f"{p.num_parameters(p.encoder):>12,}{aligner:>10,}"
            )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bridgepolicy", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("smoke", help="train a head briefly on synthetic two-mode data and check it")
    s.add_argument("--head", default="bridge", choices=["bridge", "diffusion", "flow", "regression", "all"])
    s.add_argument("--steps", type=int, default=300)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default="outputs/smoke")
    s.set_defaults(func=_smoke)
    i = sub.add_parser("info", help="print the parameter count of every head and U-Net preset")
    i.set_defaults(func=_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
