"""Rollouts of a policy in a simulated task: success rate with a confidence interval, per-episode results.

Several environments step in lockstep and the policy sees their observations as one batch. Episode k
starts from seed ``seed + k``, so a result names exactly the start states it was measured on.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bridgepolicy.envs import registry
from bridgepolicy.keys import IMAGE, POINT_CLOUD, STATE
from bridgepolicy.policies import Policy


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate (sound at 0 and n successes, unlike the normal one)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def env_config_for(dataset_attrs: dict[str, Any], overrides: dict[str, Any] | None = None):
    """The environment a dataset was collected in (task, camera, crop, N), with overrides; an override of
    the task to another simulator's task starts from that simulator's defaults."""
    recorded = dict(dataset_attrs.get("env", {}))
    if not recorded and "task" in dataset_attrs:
        recorded = {"task": dataset_attrs["task"]}
    for k in ("render_image", "render_depth"):
        recorded.pop(k, None)
    overrides = dict(overrides or {})
    if "task" in overrides and "task" in recorded and (
            registry.simulator_of(overrides["task"]) != registry.simulator_of(recorded["task"])):
        recorded = {"n_points": recorded["n_points"]} if "n_points" in recorded else {}
    merged = {**recorded, **overrides}
    if "task" not in merged:
        raise ValueError("the dataset does not record its task: give the environment's task explicitly")
    return registry.config_from_dict(merged)


def check_compatible(policy: Policy, env_cfg) -> None:
    c = policy.config
    state_dim, action_dim = registry.dims(env_cfg)
    if c.action_dim != action_dim or c.state_dim != state_dim:
        raise ValueError(
            f"the policy acts in {c.action_dim} dimensions from a {c.state_dim}-dim state, but {env_cfg.task}'s "
            f"action is {action_dim}-dim and its state {state_dim}-dim: it was trained on other data"
        )
    if env_cfg.n_points != c.n_points:
        raise ValueError(f"the environment samples {env_cfg.n_points} points, the policy expects {c.n_points}")


@torch.no_grad()
def evaluate(
    policy: Policy,
    env_config,
    episodes: int = 20,
    n_envs: int = 10,
    seed: int = 100_000,
    gifs: int = 0,
    out: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Roll out ``episodes`` episodes, ``n_envs`` at a time; writes ``eval.json`` (and GIFs) into ``out``.

    ``env_config`` is any simulator's config (envs.registry). Its success rule decides what counts: under
    "first" (MetaWorld) an episode ends at its first success; under "final" (Adroit) it runs to its end and
    succeeds if the goal holds at the last step ("steps" is then the step the goal was first reached)."""
    from tqdm import tqdm

    check_compatible(policy, env_config)
    if IMAGE in policy.observation_keys:  # rendered only for the heads that read images, at the policy's size
        env_config = dataclasses.replace(env_config, render_image=True,
                                         rgb_size=tuple(policy.config.image_encoder.image_size))
    policy.eval()
    n_envs = max(1, min(n_envs, episodes))
    until_end = registry.success_rule(env_config) == "final"
    envs = [registry.make_env(env_config) for _ in range(n_envs)]
    results: list[dict[str, Any]] = []
    frames: dict[int, list[np.ndarray]] = {}
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, desc=f"eval {env_config.task}", unit="ep", disable=not progress)
    try:
        for first in range(0, episodes, n_envs):
            ids = list(range(first, min(first + n_envs, episodes)))
            active = envs[: len(ids)]
            obs = [env.reset(seed=seed + k)[0] for env, k in zip(active, ids)]
            done = [False] * len(ids)
            measures: list[dict[str, dict[str, float]]] = [{} for _ in ids]  # name -> best and final
            success_at: list[int | None] = [None] * len(ids)
            final_success = [False] * len(ids)
            policy.reset()
            gen = torch.Generator(device=policy.device).manual_seed(seed + first)
            for t in range(env_config.max_episode_steps):
                for j, k in enumerate(ids):
                    if k < gifs and not done[j]:
                        frames.setdefault(k, []).append(active[j].render_rgb())
                batch = {
                    STATE: torch.from_numpy(np.stack([o["agent_pos"] for o in obs])),
                    POINT_CLOUD: torch.from_numpy(np.stack([o["point_cloud"] for o in obs])),
                }
                if IMAGE in policy.observation_keys:
                    batch[IMAGE] = torch.from_numpy(np.stack([o["image"] for o in obs]))
                actions = policy.select_action(batch, generator=gen).cpu().numpy()
                # The next frame is rendered only if the policy will read it: with more actions queued than it
                # keeps frames, it leaves the history before the next chunk is predicted, so the last frame
                # stands in for it (the same actions, bit for bit; a render and a cloud saved per env step)
                observe = policy.queued_actions < policy.config.n_obs_steps
                for j, env in enumerate(active):
                    if done[j]:
                        continue  # finished episodes keep their last observation in the batch
                    frame, _, _, truncated, info = env.step(actions[j], observe=observe)
                    obs[j] = frame if frame is not None else obs[j]
                    if hasattr(env, "goal_measures"):
                        for name, value in env.goal_measures().items():
                            kept = measures[j].setdefault(name, {"best": value})
                            kept["best"], kept["final"] = max(kept["best"], value), value
                    if info["success"] and success_at[j] is None:
                        success_at[j] = t + 1
                    final_success[j] = info["success"]
                    if (info["success"] and not until_end) or truncated:
                        done[j] = True
                        bar.update(1)
                if all(done):
                    break
            for j, k in enumerate(ids):
                ok = registry.episode_succeeded(env_config, success_at[j], final_success[j])
                results.append({"episode": k, "seed": seed + k, "success": ok,
                                "steps": success_at[j] if success_at[j] is not None else env_config.max_episode_steps,
                                **({"measures": rounded(measures[j])} if measures[j] else {})})
    finally:
        bar.close()
        for env in envs:
            env.close()
    n_ok = sum(r["success"] for r in results)
    lo, hi = wilson_interval(n_ok, len(results))
    steps_ok = [r["steps"] for r in results if r["success"]]
    summary = {
        "task": env_config.task,
        "episodes": len(results),
        "success_rate": n_ok / len(results),
        "ci95": [round(lo, 4), round(hi, 4)],
        "mean_steps_to_success": float(np.mean(steps_ok)) if steps_ok else None,
        "seeds": [seed, seed + episodes - 1],
        "seconds": round(time.perf_counter() - t0, 1),
        **({"measures": mean_measures(results)} if any("measures" in r for r in results) else {}),
        "per_episode": results,
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.json").write_text(json.dumps(summary, indent=2))
        for k, images in frames.items():
            write_gif(images, out / f"rollout_{k:02d}.gif")
    return summary


def rounded(measures: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    return {name: {k: round(float(v), 4) for k, v in kept.items()} for name, kept in measures.items()}


def mean_measures(results: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Each goal measure's best and final value, averaged over the episodes (the environment's
    ``goal_measures``: how far the failures got, where success alone says nothing)."""
    kept = [r["measures"] for r in results if "measures" in r]
    names = sorted({name for m in kept for name in m})
    return {name: {k: round(float(np.mean([m[name][k] for m in kept if name in m])), 4) for k in ("best", "final")}
            for name in names}


def write_gif(images: list[np.ndarray], path: Path, fps: int = 20) -> Path:
    from PIL import Image

    pil = [Image.fromarray(im) for im in images]
    pil[0].save(path, save_all=True, append_images=pil[1:], duration=int(1000 / fps), loop=0)
    return path
