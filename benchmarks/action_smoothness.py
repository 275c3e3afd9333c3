"""How smooth demonstrations are, and how an Adroit planner's settings trade success against smoothness.

    .venv/bin/python benchmarks/action_smoothness.py data benchmarks/data/adroit-hammer_10ep_256pts.zarr [...]
    .venv/bin/python benchmarks/action_smoothness.py planner --task adroit-hammer --seeds 0 1 4 6 \\
        --set smoothing=0.7 --set sigma=0.8

Both print, per episode or dataset, the mean step-to-step change of the actions |a_t - a_(t-1)|, and the
lag-1 autocorrelation of each episode's actions about their mean (1: each action follows from the last;
0: white noise). ``data`` measures a dataset's actions on the normaliser's [-1, 1] scale (the dataset's
min and max per channel, what the policies learn) and adds their mean spread |a - mean|; ``planner`` runs
the task's planner with the settings changed by ``--set`` (without rendering, seeded as ``collect`` seeds
it) and measures the executed actions on the action space's [-1, 1], with whether the episode succeeded.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np


def smoothness(actions: np.ndarray) -> tuple[float, float]:
    """(mean |a_t - a_(t-1)|, lag-1 autocorrelation about the mean) of one episode's (T, A) actions."""
    centred = actions - actions.mean(0)
    lag1 = (centred[1:] * centred[:-1]).sum() / max(float((centred * centred).sum()), 1e-9)
    return float(np.abs(np.diff(actions, axis=0)).mean()), float(lag1)


def measure_datasets(paths: list[str]) -> None:
    from bridgepolicy.data.dataset import load_dataset

    print("| dataset | steps | action dims | mean abs step change | mean abs spread | lag-1 autocorrelation |")
    print("|---|---|---|---|---|---|")
    for path in paths:
        demos = load_dataset(path)
        a = np.asarray(demos.data["action"], dtype=np.float64)
        lo, hi = a.min(0), a.max(0)
        scaled = 2 * (a - lo) / np.maximum(hi - lo, 1e-6) - 1
        per_episode = [smoothness(scaled[demos.episode_slice(i)]) for i in range(demos.n_episodes)]
        step, lag1 = np.mean(per_episode, axis=0)
        spread = np.abs(scaled - scaled.mean(0)).mean()
        print(f"| {path.rstrip('/').split('/')[-1]} | {len(a)} | {a.shape[1]} | {step:.3f} | {spread:.3f} | {lag1:.2f} |")


def probe_planner(task: str, seeds: list[int], overrides: dict) -> None:
    from bridgepolicy.data.collect import expert_success
    from bridgepolicy.envs import registry
    from bridgepolicy.envs.adroit_expert import SETTINGS, PlannerExpert

    task = registry.resolve_task(task)
    expert = PlannerExpert(task, dataclasses.replace(SETTINGS[task], **overrides))
    env = registry.make_env(registry.env_config(task, n_points=64))
    try:
        for seed in seeds:
            actions: list = []
            r = expert_success(env, seed, expert, actions)
            ok, first = r["success"], r["first_success_step"]
            step, lag1 = smoothness(np.asarray(actions, dtype=np.float64))
            print(f"{task} {overrides} seed {seed}: {'success' if ok else 'failure'} (first success at {first}), "
                  f"mean abs step change {step:.3f}, lag-1 autocorrelation {lag1:.2f}, "
                  f"{r['seconds']:.0f} s", flush=True)
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    d = sub.add_parser("data", help="the actions of datasets")
    d.add_argument("paths", nargs="+")
    p = sub.add_parser("planner", help="an Adroit planner's executed actions, with changed settings")
    p.add_argument("--task", required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a PlannerSettings field (a number), e.g. smoothing=0.7")
    args = ap.parse_args()
    if args.what == "data":
        measure_datasets(args.paths)
        return
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set takes KEY=VALUE, got {item!r}")
        overrides[key] = json.loads(value)
    probe_planner(args.task, args.seeds, overrides)


if __name__ == "__main__":
    main()
