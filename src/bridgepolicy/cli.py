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


def _collect(args: argparse.Namespace) -> int:
    from bridgepolicy.data.collect import CollectConfig, collect
    from bridgepolicy.envs.metaworld import MetaWorldConfig

    env = MetaWorldConfig(task=args.task, n_points=args.n_points, camera=args.camera)
    config = CollectConfig(
        episodes=args.episodes, seed=args.seed, max_attempts=args.max_attempts,
        save_image=args.save_image, save_depth=args.save_depth, env=env,
    )
    _, report = collect(config, out=args.out, overwrite=args.overwrite)
    print(f"{env.task}: {report.summary()}")
    print(f"wrote {args.out}")
    return 0


def _show(args: argparse.Namespace) -> int:
    from bridgepolicy import viz

    if (args.path is None) == (args.task is None):
        raise SystemExit("show: give a dataset PATH or --task NAME (one of them)")
    if args.task:
        frames = viz.env_frames(args.task, args.frames, args.seed)
        title = f"{frames[0].title.split(' step')[0]}: camera and point cloud (seed {args.seed})"
    else:
        frames = viz.dataset_frames(args.path, args.frames, args.episode)
        title = f"{args.path}"
    out = viz.draw(frames, args.out, title)
    print(f"wrote {out}")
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
    c = sub.add_parser("collect", help="record successful expert demonstrations of a MetaWorld task")
    c.add_argument("--task", required=True, help="e.g. drawer-open (v3 and paper names are accepted)")
    c.add_argument("--episodes", type=int, default=10)
    c.add_argument("--out", required=True, help="path of the zarr dataset to write")
    c.add_argument("--seed", type=int, default=0, help="first episode seed; later episodes use the next seeds")
    c.add_argument("--max-attempts", type=int, default=None, help="give up after this many tries (3 x episodes)")
    c.add_argument("--n-points", type=int, default=512)
    c.add_argument("--camera", default="corner2")
    c.add_argument("--save-image", action="store_true", help="also store the RGB frames (data/img)")
    c.add_argument("--save-depth", action="store_true", help="also store the depth frames (data/depth)")
    c.add_argument("--overwrite", action="store_true")
    c.set_defaults(func=_collect)
    v = sub.add_parser("show", help="picture a dataset or a live task: camera image beside the point cloud")
    v.add_argument("path", nargs="?", help="a dataset written by collect")
    v.add_argument("--task", help="render a live episode of this task's expert instead")
    v.add_argument("--frames", type=int, default=3)
    v.add_argument("--episode", type=int, default=0)
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--out", default="outputs/show.png")
    v.set_defaults(func=_show)
    i = sub.add_parser("info", help="print the parameter count of every head and U-Net preset")
    i.set_defaults(func=_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, KeyError, FileNotFoundError, FileExistsError, RuntimeError) as e:
        # Errors the library raises for bad input carry their own explanation: no traceback.
        print(f"bridgepolicy {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
