"""What an Adroit expert does, action by action: where the palm and the task's object are, and what the hand
touches.

    .venv/bin/python benchmarks/expert_trace.py --task adroit-hammer --seed 0 --actions 30 --every 3

Runs the task's expert from ``reset(seed)`` without rendering (seeded as ``collect`` seeds it) and prints, every
``--every`` actions, the palm's centre (S_grasp), the object's position (the hammer's or the pen's body, the
door's handle site) with the environment's goal measures (the door's latch and hinge, the nail's depth, the
pen's cosine), and the bodies that touch the object: a grasp shows as contacts, a throw as none while the object
rises.
"""

from __future__ import annotations

import argparse

import numpy as np

from bridgepolicy.envs import registry


def trace(task: str, seed: int, actions: int, every: int) -> None:
    task = registry.resolve_task(task)
    if not task.startswith("adroit-"):
        raise SystemExit(f"expert_trace reads Adroit's models; {task!r} is not an Adroit task")
    env = registry.make_env(registry.env_config(task, n_points=64))
    try:
        expert = registry.expert_policy(task)
        env.reset(seed=seed)
        expert.reset(env, seed)
        m, d = env.sim.model, env.sim.data
        door = task == "adroit-door"
        touched = {m.body("latch").id, m.body("door").id} if door else {m.body("Object").id}
        for t in range(actions):
            env.step(expert.act(env), observe=False)
            if t % every and t != actions - 1:
                continue
            obj = d.site_xpos[m.site("S_handle").id] if door else d.xpos[m.body("Object").id]
            contacts = sorted({m.body(m.geom_bodyid[g]).name for c in d.contact[:d.ncon]
                               for g, other in ((c.geom1, c.geom2), (c.geom2, c.geom1))
                               if m.geom_bodyid[other] in touched and m.geom_bodyid[g] not in touched})
            extra = " ".join(f"{name} {value:.3f}" for name, value in env.goal_measures().items())
            print(f"{t:3d} palm {np.round(d.site_xpos[m.site('S_grasp').id], 3)} object {np.round(obj, 3)} "
                  f"{extra} touching: {', '.join(contacts) or '-'}", flush=True)
    finally:
        env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--actions", type=int, default=100)
    p.add_argument("--every", type=int, default=1)
    args = p.parse_args()
    trace(args.task, args.seed, args.actions, max(args.every, 1))


if __name__ == "__main__":
    main()
