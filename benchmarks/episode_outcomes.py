"""Which evaluation episodes the trained policies of a task fail: a task whose policies all fail the same
episodes has a ceiling that no head or setting moves, and the episodes' start states say why.

    .venv/bin/python benchmarks/episode_outcomes.py pick-place-wall [--runs benchmarks/runs] [--match REGEX]
        [--expert [--demos 10]]

Reads the final evaluation (``eval/eval.json``, its ``per_episode`` list) of every run folder named
``TASK__...`` under ``--runs`` (one level of suite folders below it), ``--match`` keeping the runs whose name
the regular expression finds. Prints one markdown row per evaluation seed: in how many runs the episode
failed, and, with ``--expert`` (MetaWorld tasks), whether the scripted expert solves it from the same start,
where the object and the goal are (the goal sits in the simulator's state, not in a cloud with its marker
hidden), how far the object starts from where it started in the demonstrations (the expert's episodes from seeds
0 to ``--demos`` - 1, as ``collect`` draws them), and how close the goal comes to the paths along which the
expert carried the object in them: a policy that cannot see the goal succeeds where the path it imitates passes
within the task's success radius of it.
"""

from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def outcomes(runs: Path, task: str, match: str | None = None) -> tuple[list[str], dict[int, list[bool]]]:
    """The runs read and, per evaluation seed, each run's success on it (runs in the order of ``names``)."""
    names, by_seed = [], {}
    for path in sorted(runs.glob(f"*/{task}__*/eval/eval.json")):
        name = path.parent.parent.name
        if match and not re.search(match, name):
            continue
        names.append(name)
        for e in json.loads(path.read_text())["per_episode"]:
            by_seed.setdefault(int(e["seed"]), []).append(bool(e["success"]))
    return names, by_seed


@dataclass
class Start:
    expert_solves: bool
    obj: np.ndarray  # the object's position at the start
    goal: np.ndarray
    obj_to_demo_starts: float  # metres to the nearest of the demonstrations' object starts
    goal_to_demo_paths: float  # metres to the nearest point the demonstrations carried the object through


def expert_starts(task: str, seeds: list[int], demos: int) -> dict[int, Start]:
    """Per seed: whether the scripted expert solves it from ``reset(seed)`` (``data.collect.expert_success``,
    without rendering), and where the start stands against the expert's episodes from seeds 0 to ``demos`` - 1."""
    from bridgepolicy.data.collect import expert_success
    from bridgepolicy.envs.metaworld import expert_policy, make_env

    env, expert = make_env(task), expert_policy(task)
    try:
        starts, path = [], []
        for seed in range(demos):
            env.reset(seed=seed)
            starts.append(env.raw_obs[4:7].copy())
            expert_success(env, seed, expert, after_step=lambda e: path.append(e.raw_obs[4:7].copy()))
        out = {}
        for seed in seeds:
            env.reset(seed=seed)
            obj, goal = env.raw_obs[4:7].copy(), env.raw_obs[-3:].copy()
            out[seed] = Start(expert_success(env, seed, expert)["success"], obj, goal,
                              float(np.linalg.norm(np.asarray(starts) - obj, axis=1).min()),
                              float(np.linalg.norm(np.asarray(path) - goal, axis=1).min()))
        return out
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task")
    ap.add_argument("--runs", type=Path, default=Path("benchmarks/runs"))
    ap.add_argument("--match", help="keep the runs whose folder name this regular expression finds")
    ap.add_argument("--expert", action="store_true", help="also roll the scripted expert out from each start")
    ap.add_argument("--demos", type=int, default=10, help="demonstrations whose object paths --expert measures")
    args = ap.parse_args()
    names, by_seed = outcomes(args.runs, args.task, args.match)
    if not names:
        raise SystemExit(f"no run of {args.task!r} with an eval/eval.json under {args.runs}")
    print(f"{len(names)} runs of {args.task}; final evaluation, {len(by_seed)} episodes\n")
    head = "| seed | failed in |"
    if args.expert:
        head += " expert | object | goal | object to the demos' starts (cm) | goal to the demos' paths (cm) |"
    print(head)
    print("|---" * (head.count("|") - 1) + "|")
    starts = expert_starts(args.task, sorted(by_seed), args.demos) if args.expert else {}
    for seed, wins in sorted(by_seed.items()):
        row = f"| {seed} | {wins.count(False)} of {len(wins)} |"
        if seed in starts:
            st = starts[seed]
            row += (f" {'solves' if st.expert_solves else 'fails'} | {st.obj.round(3).tolist()} | "
                    f"{st.goal.round(3).tolist()} | {100 * st.obj_to_demo_starts:.1f} | "
                    f"{100 * st.goal_to_demo_paths:.1f} |")
        print(row)
    never = [s for s, w in sorted(by_seed.items()) if not any(w)]
    print(f"\nfailed in every run: {len(never)} of {len(by_seed)} episodes ({never})")
    if starts:
        fail = [by_seed[s].count(False) / len(by_seed[s]) for s in sorted(by_seed)]
        for name in ("obj_to_demo_starts", "goal_to_demo_paths"):
            r = np.corrcoef(fail, [getattr(starts[s], name) for s in sorted(by_seed)])[0, 1]
            print(f"correlation of an episode's failure rate with {name}: {r:+.2f}")


if __name__ == "__main__":
    main()
