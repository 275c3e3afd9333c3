"""The main job: demonstrations, training and evaluation of BridgePolicy on one MetaWorld task, with a
report folder a person can open (``report.md``, the training curve, the success rate, rollout GIFs)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from bridgepolicy.configs import Range, to_dict, validate


@dataclass
class RunConfig:
    task: str = "door-open"
    head: str = "bridge"
    episodes: int = 10  # expert demonstrations
    n_points: int = 256  # the cpu preset's cloud size
    preset: str = "cpu"
    train: dict = field(default_factory=dict)  # TrainConfig overrides on top of the preset
    eval_episodes: int = 20
    gifs: int = 2
    seed: int = 0
    out: str = "outputs/run"

    LIMITS: ClassVar[dict[str, Range]] = {"episodes": Range(1), "n_points": Range(1), "eval_episodes": Range(1),
                                          "gifs": Range(0)}

    def __post_init__(self) -> None:
        validate(self)


def run(config: RunConfig) -> dict[str, Any]:
    from bridgepolicy.data.collect import CollectConfig, collect
    from bridgepolicy.envs import registry
    from bridgepolicy.networks.images import DP_IMAGE_SIZE
    from bridgepolicy.policies import reads_images
    from bridgepolicy.train import preset, train

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = out / f"{config.task}.zarr"
    images = reads_images(config.head)  # dp: the RGB frames too
    extra = {"rgb_size": DP_IMAGE_SIZE} if images else {}
    env = registry.env_config(config.task, n_points=config.n_points, **extra)
    if not data.exists():
        _, report = collect(CollectConfig(episodes=config.episodes, seed=config.seed, env=env, save_image=images),
                            out=data)
        print(f"collect: {report.summary()}", flush=True)
    t_collect = time.perf_counter() - t0
    overrides = dict(config.train)
    overrides["eval"] = {"episodes": config.eval_episodes, "gifs": config.gifs, **config.train.get("eval", {})}
    train_cfg = preset(config.preset, dataset=str(data), head=config.head, seed=config.seed, out=str(out / "train"),
                       **overrides)
    result = train(train_cfg, resume=True)
    total = time.perf_counter() - t0
    summary = dict(result.summary)
    summary.update({"task": config.task, "collect_seconds": round(t_collect, 1), "total_seconds": round(total, 1),
                    "run_config": to_dict(config)})
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _plot_curve(out / "train" / "metrics.jsonl", out / "training_curve.png")
    _write_report(out, summary, result.final_eval)
    return summary


def _plot_curve(metrics: Path, png: Path) -> None:
    import numpy as np

    from bridgepolicy.viz import figure

    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "loss" in r or "val/loss" in r]
    keys = [k for k in ("loss", "loss_db", "loss_align", "val/loss") if any(k in r for r in rows)]
    with figure(png, (7, 4)) as (fig, ax):
        for k in keys:
            pts = np.array([(r["step"], r[k]) for r in rows if k in r])
            ax.plot(pts[:, 0], pts[:, 1], marker="o" if len(pts) < 5 else None, label=k)
        ax.set_xlabel("gradient step")
        ax.set_ylabel("training loss")
        ax.set_yscale("log")
        ax.legend()
        ax.grid(alpha=0.3)


def _write_report(out: Path, s: dict[str, Any], final_eval: dict[str, Any] | None) -> None:
    lines = [
        f"# {s['head']} on {s['task']}",
        "",
        f"- demonstrations: {s['run_config']['episodes']} expert episodes ({s['collect_seconds']} s to collect)",
        f"- training: {s['steps']} gradient steps, {s['train_seconds']} s ({s['seconds_per_step']} s per step), "
        f"final loss {s['final_loss']:.4f}",
    ]
    if final_eval is not None:
        lo, hi = final_eval["ci95"]
        steps = final_eval["mean_steps_to_success"]
        lines.append(
            f"- **success rate {final_eval['success_rate']:.2f}** (95% CI {lo:.2f}-{hi:.2f}) over "
            f"{final_eval['episodes']} episodes, seeds {final_eval['seeds'][0]}-{final_eval['seeds'][1]}"
            + (f"; {steps:.0f} steps to success on average" if steps else "")
        )
    lines += [f"- total time {s['total_seconds']} s", "", "![training curve](training_curve.png)", ""]
    for gif in sorted((out / "train" / "eval").glob("*.gif")):
        lines.append(f"![{gif.stem}](train/eval/{gif.name})")
    (out / "report.md").write_text("\n".join(lines) + "\n")
