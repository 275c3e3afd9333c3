"""One registry of simulated task suites: a task name leads to its simulator's config, environment and expert.

The command line, the collector, the evaluator and the benchmark reach a simulator only through here, so a
new simulator is one module (listed in ``SIMULATORS``) that defines:

  * ``TASK_NAMES`` (canonical names, unique across simulators) and ``resolve_task(name) -> str``
    (raises ValueError with the close matches);
  * ``Config``: a dataclass with at least ``task``, ``n_points``, ``max_episode_steps``, the sensing fields of
    ``envs.sensing``, and a class attribute ``SUCCESS_RULE``: "first" (an episode ends at its first success)
    or "final" (it runs to its end and succeeds if the goal holds at the last step);
  * ``Env``: the gymnasium environment built from a ``Config`` (``reset(seed=)``, ``step(action, observe=)``,
    ``render_rgb``, ``full_cloud``, ``gripper_position``, ``raw_obs``, ``close``; observation dict with
    ``point_cloud`` and ``agent_pos``), with ``state_dim(config)`` and ``action_dim(task)`` for its shapes;
  * ``expert_policy(task) -> Expert``: ``reset(env, seed)`` before an episode, ``act(env) -> action``;
    ``EXPERT_SOURCE``: a line naming where the experts come from, stored with every dataset;
  * ``task_group(task) -> str``: the group a report files the task under (MetaWorld's difficulty levels);
  * optionally ``Env.goal_measures() -> dict[str, float]``: how far an episode has got, each number higher when
    closer to the goal (Adroit's door: its latch's and hinge's angles); the evaluator records each one's best
    and last value per episode.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Protocol

import numpy as np


class Expert(Protocol):
    def reset(self, env: Any, seed: int) -> None: ...

    def act(self, env: Any) -> np.ndarray: ...


@dataclass(frozen=True)
class Simulator:
    name: str
    module: str
    about: str

    def load(self) -> ModuleType:
        return importlib.import_module(self.module)

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(self.load().TASK_NAMES)


SIMULATORS: tuple[Simulator, ...] = (
    Simulator("metaworld", "bridgepolicy.envs.metaworld", "MetaWorld v3: 50 tabletop tasks, a Sawyer gripper"),
    Simulator("adroit", "bridgepolicy.envs.adroit", "Adroit (gymnasium-robotics): a 24-DoF hand; door, hammer, pen"),
)


def all_tasks() -> tuple[str, ...]:
    return tuple(t for sim in SIMULATORS for t in sim.tasks)


def simulator_of(task: str) -> Simulator:
    """The simulator that knows ``task`` (any of its accepted spellings); a ValueError with the close
    matches among every simulator's tasks otherwise."""
    for sim in SIMULATORS:
        try:
            sim.load().resolve_task(task)
            return sim
        except ValueError:
            continue
    short = task.strip().lower()
    names = all_tasks()
    close = difflib.get_close_matches(short, names, n=4, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    sims = ", ".join(f"{s.name} ({len(s.tasks)} tasks)" for s in SIMULATORS)
    raise ValueError(f"unknown task {task!r}{hint} (simulators: {sims}; `bridgepolicy tasks` lists them)")


def resolve_task(task: str) -> str:
    """A task's canonical name, in whichever simulator holds it."""
    return simulator_of(task).load().resolve_task(task)


def config_class(task: str) -> type:
    return simulator_of(task).load().Config


def env_config(task: str, **fields: Any):
    """The config of ``task``'s environment, with the given fields set."""
    return config_class(task)(task=task, **fields)


def config_from_dict(fields: dict[str, Any]):
    """An environment config from its dict form (as stored in a dataset's attributes); the task picks the
    simulator."""
    from bridgepolicy.configs import from_dict

    if "task" not in fields:
        raise ValueError("an environment config needs its task")
    return from_dict(config_class(fields["task"]), fields)


def _module_of(config: Any) -> ModuleType:
    for sim in SIMULATORS:
        module = sim.load()
        if isinstance(config, module.Config):
            return module
    names = ", ".join(f"{s.load().Config.__name__}" for s in SIMULATORS)
    raise TypeError(f"not an environment config: {type(config).__name__} (expected one of {names})")


def is_env_config(config: Any) -> bool:
    return dataclasses.is_dataclass(config) and any(isinstance(config, s.load().Config) for s in SIMULATORS)


def make_env(config: Any):
    return _module_of(config).Env(config)


def expert_policy(task: str) -> Expert:
    return simulator_of(task).load().expert_policy(resolve_task(task))


def expert_source(task: str) -> str:
    return simulator_of(task).load().EXPERT_SOURCE


def dims(config: Any) -> tuple[int, int]:
    """(state_dim, action_dim) of the environment ``config`` makes."""
    module = _module_of(config)
    return module.state_dim(config), module.action_dim(config.task)


def success_rule(config: Any) -> str:
    return _module_of(config).Config.SUCCESS_RULE


def episode_succeeded(config: Any, first_success: int | None, last_success: bool) -> bool:
    """An episode's outcome by its simulator's rule: any success ("first"), or success at its last step
    ("final"). The one place the collector, the expert measurement and the evaluator decide it."""
    return bool(last_success) if success_rule(config) == "final" else first_success is not None


def task_group(task: str) -> str:
    return simulator_of(task).load().task_group(resolve_task(task))
