"""Cost of MetaWorld steps with point clouds, and of collecting expert episodes, on this machine.

    .venv/bin/python benchmarks/env_speed.py [--tasks drawer-open pick-place] [--steps 200]

Prints markdown tables: per-step time of physics alone and of each stage of the point-cloud pipeline,
for several (image size, N) settings; and seconds per collected episode.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bridgepolicy import pointcloud as pcl
from bridgepolicy.data.collect import CollectConfig, collect
from bridgepolicy.envs.metaworld import MetaWorldConfig, make_env


def ms(f, n):
    t0 = time.perf_counter()
    for _ in range(n):
        out = f()
    return (time.perf_counter() - t0) / n * 1e3, out


def stage_table(task: str, steps: int) -> None:
    print(f"\n### {task}: per-step cost (ms), {steps} steps with random actions\n")
    print("| image | N | physics step | depth render | unproject | crop | FPS bucket | FPS exact | full env.step |")
    print("|---|---|---|---|---|---|---|---|---|")
    for size, n in (((128, 128), 512), ((128, 128), 1024), ((192, 192), 2048)):
        env = make_env(task, image_size=size, n_points=n)
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, (steps, 4))
        it = iter(actions)
        phys, _ = ms(lambda: env.env.step(next(it)), steps // 2)
        depth_ms, depth = ms(env.render_depth, 20)
        T = env.camera_pose()
        unp_ms, pts = ms(lambda: pcl.depth_to_points(depth, env.K, T), 20)
        crop_ms, kept = ms(lambda: pcl.crop(pts, env.config.crop_low, env.config.crop_high), 20)
        fb, _ = ms(lambda: pcl.farthest_point_sample(kept, n, "bucket"), 10)
        fe, _ = ms(lambda: pcl.farthest_point_sample(kept, n, "exact"), 5)
        env.reset(seed=0)
        it = iter(actions)
        full, _ = ms(lambda: env.step(next(it)), steps // 2)
        print(f"| {size[0]}x{size[1]} | {n} ({len(kept)} kept) | {phys:.2f} | {depth_ms:.2f} | {unp_ms:.2f} | {crop_ms:.2f} | {fb:.2f} | {fe:.2f} | {full:.2f} |")
        env.close()


def collection_table(tasks: list[str], episodes: int) -> None:
    print(f"\n### Collecting {episodes} expert episodes (128x128, N = 512)\n")
    print("| task | kept | dropped | mean length | seconds | s per episode |")
    print("|---|---|---|---|---|---|")
    for task in tasks:
        _, r = collect(CollectConfig(episodes=episodes, env=MetaWorldConfig(task=task)), out=None, progress=False)
        n = len(r.kept_seeds) + len(r.dropped_seeds)
        print(f"| {task} | {len(r.kept_seeds)} | {len(r.dropped_seeds)} | {np.mean(r.episode_lengths):.0f} | {r.seconds:.1f} | {r.seconds / n:.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tasks", nargs="+", default=["drawer-open", "pick-place"])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--collect-only", action="store_true")
    args = ap.parse_args()
    if not args.collect_only:
        for task in args.tasks:
            stage_table(task, args.steps)
    collection_table(args.tasks, args.episodes)


if __name__ == "__main__":
    main()
