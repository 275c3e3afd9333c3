"""How many points of a MetaWorld cloud fall on the goal marker, shown and hidden, at each cloud size: whether
showing the marker (``hide_sites=False``) puts the goal into what a policy reads at all.

    .venv/bin/python benchmarks/goal_marker_points.py [TASK ...] [--points 256 512] [--starts 20]

For each task, cloud size and marker setting, the first frame of ``--starts`` episodes from the evaluation seeds
(100000, 100001, ...): the number of cloud points within the goal site's radius plus 5 mm of its centre (the
goal is the last three entries of MetaWorld's state), printed as min / median / max and the number of starts with
none. Hidden, the count is of whatever else lies there (the object, when it starts near its goal).
"""

from __future__ import annotations

import argparse

import numpy as np

MARGIN = 0.005  # metres beyond the marker's radius: a depth pixel's footprint at the camera's range


def goal_site(env) -> tuple[np.ndarray, float]:
    """The goal's position and the radius of the model's site drawn there (the site nearest the goal)."""
    goal = env.raw_obs[-3:]
    data, model = env.env.data, env.env.model
    nearest = int(np.argmin(np.linalg.norm(data.site_xpos - goal, axis=1)))
    return goal, float(model.site_size[nearest][0])


def marker_points(task: str, n_points: int, shown: bool, seeds: list[int]) -> list[int]:
    from bridgepolicy.envs.metaworld import make_env

    env = make_env(task, n_points=n_points, hide_sites=not shown)
    try:
        counts = []
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            goal, radius = goal_site(env)
            dist = np.linalg.norm(obs["point_cloud"][:, :3] - goal, axis=1)
            counts.append(int((dist < radius + MARGIN).sum()))
        return counts
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tasks", nargs="*", default=["pick-place", "pick-place-wall", "coffee-pull"])
    ap.add_argument("--points", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--starts", type=int, default=20)
    args = ap.parse_args()
    seeds = list(range(100_000, 100_000 + args.starts))
    print(f"points within the goal marker's radius + {MARGIN * 1000:.0f} mm, first frame of {args.starts} starts\n")
    print("| task | points | marker | min / median / max | starts with none |")
    print("|---|---|---|---|---|")
    for task in args.tasks:
        for n in args.points:
            for shown in (True, False):
                c = marker_points(task, n, shown, seeds)
                print(f"| {task} | {n} | {'shown' if shown else 'hidden'} | {min(c)} / {np.median(c):g} / {max(c)} | "
                      f"{c.count(0)} of {len(c)} |")


if __name__ == "__main__":
    main()
