"""Expert demonstrations of a simulated task (MetaWorld's scripted policies, the Adroit experts), kept only
when they succeed."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np

from bridgepolicy.configs import Range, validate
from bridgepolicy.data.dataset import check_target, write_dataset
from bridgepolicy.envs import registry
from bridgepolicy.envs.metaworld import MetaWorldConfig


@dataclass
class CollectConfig:
    episodes: int = 10
    seed: int = 0  # episode k tries seeds seed, seed + 1, ... in order; seeds are never reused
    max_attempts: int | None = None  # default: 10 x episodes (the Adroit planners succeed in 1 of 3 to 5 of 6)
    steps_after_success: int = 0  # keep recording this many steps after the first success
    save_image: bool = False  # also store data/img (costs an RGB render per step)
    save_depth: bool = False
    env: Any = field(default_factory=MetaWorldConfig)  # any simulator's config (envs.registry)

    LIMITS: ClassVar[dict[str, Range]] = {"episodes": Range(1), "max_attempts": Range(1),
                                          "steps_after_success": Range(0)}

    def __post_init__(self) -> None:
        validate(self)
        if isinstance(self.env, dict):
            self.env = registry.config_from_dict(self.env)
        if not registry.is_env_config(self.env):
            raise TypeError(f"CollectConfig.env must be an environment config, got {type(self.env).__name__}")


@dataclass
class CollectReport:
    kept_seeds: list[int]
    dropped_seeds: list[int]
    episode_lengths: list[int]
    seconds: float

    @property
    def expert_success_rate(self) -> float:
        """Successes over attempts: the expert's own rate on the seeds it tried."""
        return len(self.kept_seeds) / max(len(self.kept_seeds) + len(self.dropped_seeds), 1)

    def summary(self) -> str:
        n = len(self.kept_seeds)
        attempts = n + len(self.dropped_seeds)
        mean_len = np.mean(self.episode_lengths) if self.episode_lengths else 0
        dropped = f", dropped {len(self.dropped_seeds)} failed (seeds {self.dropped_seeds})" if self.dropped_seeds else ""
        return (
            f"kept {n} successful episodes (mean length {mean_len:.0f} steps){dropped} "
            f"in {self.seconds:.1f} s ({self.seconds / max(attempts, 1):.2f} s per attempt); "
            f"expert success {n}/{attempts} ({self.expert_success_rate:.0%})"
        )


def run_expert_episode(
    env, seed: int, steps_after_success: int = 0, on_step: Callable | None = None, expert=None
) -> tuple[dict, bool]:
    """One expert rollout from ``reset(seed)``: arrays of the observations seen and actions taken, and
    whether it succeeded by the task's rule (the first success ends it, or the goal holds at the end).

    ``on_step(env, obs, t)`` is called before each action, e.g. to take pictures."""
    expert = expert or registry.expert_policy(env.config.task)
    until_end = registry.success_rule(env.config) == "final"
    obs, _ = env.reset(seed=seed)
    expert.reset(env, seed)
    frames: dict[str, list] = {"point_cloud": [], "state": [], "action": []}
    extra = [k for k in ("image", "depth") if k in obs]
    for k in extra:
        frames["img" if k == "image" else k] = []
    success_at = None
    while True:
        action = np.asarray(expert.act(env), dtype=np.float32)
        if on_step is not None:
            on_step(env, obs, len(frames["action"]))
        frames["point_cloud"].append(obs["point_cloud"])
        frames["state"].append(obs["agent_pos"])
        frames["action"].append(action)
        for k in extra:
            frames["img" if k == "image" else k].append(obs[k])
        obs, _, _, truncated, info = env.step(action)
        if info["success"] and success_at is None:
            success_at = len(frames["action"])
        if truncated or (not until_end and success_at is not None
                         and len(frames["action"]) >= success_at + steps_after_success):
            break
    ok = registry.episode_succeeded(env.config, success_at, info["success"])
    return {k: np.stack(v) for k, v in frames.items()}, ok


def expert_success(env, seed: int, expert=None, actions: list | None = None,
                   after_step: Callable | None = None) -> dict[str, Any]:
    """One expert episode without rendering observations (the expert reads the simulator): whether it
    succeeded by the task's rule, the step of its first success, and its seconds; the executed actions are
    appended to ``actions`` when it is given, and ``after_step(env)`` is called after each step (to read the
    simulator's state along the way)."""
    expert = expert or registry.expert_policy(env.config.task)
    until_end = registry.success_rule(env.config) == "final"
    t0 = time.perf_counter()
    env.reset(seed=seed)
    expert.reset(env, seed)
    first, t = None, 0
    while True:
        action = expert.act(env)
        if actions is not None:
            actions.append(action)
        _, _, _, truncated, info = env.step(action, observe=False)
        t += 1
        if after_step is not None:
            after_step(env)
        if info["success"] and first is None:
            first = t
        if truncated or (info["success"] and not until_end):
            break
    ok = registry.episode_succeeded(env.config, first, info["success"])
    return {"seed": seed, "success": ok, "first_success_step": first, "steps": t,
            "seconds": round(time.perf_counter() - t0, 2)}


def collect(config: CollectConfig, out: str | Path | None = None, overwrite: bool = False, progress: bool = True):
    """Collect ``config.episodes`` successful expert episodes; write them to ``out`` if given.

    Returns (episodes, report). Raises RuntimeError if the attempts run out first.
    """
    from tqdm import tqdm

    if out is not None:
        check_target(out, overwrite)  # before minutes of collecting, not after
    env_cfg = dataclasses.replace(config.env, render_image=config.save_image, render_depth=config.save_depth)
    env = registry.make_env(env_cfg)
    expert = registry.expert_policy(env_cfg.task)
    max_attempts = config.max_attempts or 10 * config.episodes
    kept, dropped, episodes = [], [], []
    t0 = time.perf_counter()
    bar = tqdm(total=config.episodes, desc=f"collect {env_cfg.task}", unit="ep", disable=not progress)
    try:
        seed = config.seed
        while len(episodes) < config.episodes:
            if len(kept) + len(dropped) >= max_attempts:
                raise RuntimeError(
                    f"{env_cfg.task}: only {len(episodes)} of {config.episodes} expert episodes succeeded in "
                    f"{max_attempts} attempts (failed seeds {dropped}); raise max_attempts"
                )
            ep, ok = run_expert_episode(env, seed, config.steps_after_success, expert=expert)
            if ok:
                episodes.append(ep)
                kept.append(seed)
                bar.update(1)
            else:
                dropped.append(seed)
            bar.set_postfix(dropped=len(dropped), steps=len(ep["action"]))
            seed += 1
    finally:
        bar.close()
        env.close()
    report = CollectReport(kept, dropped, [len(e["action"]) for e in episodes], time.perf_counter() - t0)
    if out is not None:
        write_dataset(out, episodes, _provenance(config, env_cfg, report, expert), overwrite=overwrite)
    return episodes, report


def _provenance(config: CollectConfig, env_cfg, report: CollectReport, expert) -> dict[str, Any]:
    versions = {}
    sim = registry.simulator_of(env_cfg.task).name
    packages = {"metaworld": ("metaworld",), "adroit": ("gymnasium-robotics",)}.get(sim, ())
    for pkg in ("bridgepolicy", *packages, "mujoco", "gymnasium", "fpsample", "zarr", "numpy"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            pass
    return {
        "source": f"bridgepolicy collect ({registry.expert_source(env_cfg.task)})",
        "simulator": sim,
        "task": env_cfg.task,
        "env": dataclasses.asdict(env_cfg),
        "seeds": report.kept_seeds,
        "dropped_seeds": report.dropped_seeds,
        "steps_after_success": config.steps_after_success,
        "versions": versions,
        # the expert's own settings where it has them (the Adroit planner's): what made these actions
        **({"expert": expert.describe()} if hasattr(expert, "describe") else {}),
    }
