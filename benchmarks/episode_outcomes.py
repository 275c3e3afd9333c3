"""Which evaluation episodes the trained policies of a task fail: a task whose policies all fail the same
episodes has a ceiling that no head or setting moves, and the episodes' start states say why.

    .venv/bin/python benchmarks/episode_outcomes.py pick-place-wall [--runs benchmarks/runs] [--match REGEX]
        [--expert]

Reads the final evaluation (``eval/eval.json``, its ``per_episode`` list) of every run folder named
``TASK__...`` under ``--runs`` (one level of suite folders below it), ``--match`` keeping the runs whose name
the regular expression finds. Prints one markdown row per evaluation seed: in how many runs the episode
failed, and, with ``--expert`` (MetaWorld tasks), whether the scripted expert solves it from the same start
and where the object and the goal are (the goal sits in the simulator's state, not in a cloud with its marker
hidden).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path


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


def expert_starts(task: str, seeds: list[int]) -> dict[int, tuple[bool, list[float], list[float]]]:
    """Per seed: the scripted expert's success from ``reset(seed)`` (``data.collect.expert_success``, without
    rendering), and the object's and the goal's positions at that start."""
    from bridgepolicy.data.collect import expert_success
    from bridgepolicy.envs.metaworld import expert_policy, make_env

    env, expert = make_env(task), expert_policy(task)
    try:
        out = {}
        for seed in seeds:
            env.reset(seed=seed)
            obj, goal = env.raw_obs[4:7].round(3).tolist(), env.raw_obs[-3:].round(3).tolist()
            out[seed] = expert_success(env, seed, expert)["success"], obj, goal
        return out
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task")
    ap.add_argument("--runs", type=Path, default=Path("benchmarks/runs"))
    ap.add_argument("--match", help="keep the runs whose folder name this regular expression finds")
    ap.add_argument("--expert", action="store_true", help="also roll the scripted expert out from each start")
    args = ap.parse_args()
    names, by_seed = outcomes(args.runs, args.task, args.match)
    if not names:
        raise SystemExit(f"no run of {args.task!r} with an eval/eval.json under {args.runs}")
    print(f"{len(names)} runs of {args.task}; final evaluation, {len(by_seed)} episodes\n")
    head = "| seed | failed in | expert | object | goal |" if args.expert else "| seed | failed in |"
    print(head)
    print("|---" * (head.count("|") - 1) + "|")
    starts = expert_starts(args.task, sorted(by_seed)) if args.expert else {}
    for seed, wins in sorted(by_seed.items()):
        row = f"| {seed} | {wins.count(False)} of {len(wins)} |"
        if seed in starts:
            ok, obj, goal = starts[seed]
            row += f" {'solves' if ok else 'fails'} | {obj} | {goal} |"
        print(row)
    never = [s for s, w in sorted(by_seed.items()) if not any(w)]
    print(f"\nfailed in every run: {len(never)} of {len(by_seed)} episodes ({never})")


if __name__ == "__main__":
    main()
