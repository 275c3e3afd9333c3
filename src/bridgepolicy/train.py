"""Training: one loop for every head, from a demonstration dataset to an EMA policy.

    result = train(TrainConfig(dataset="data/door-open.zarr", head="bridge"))

* Presets (``preset("cpu")``, ``preset("paper")``) hold every hyperparameter; the CLI only overrides.
* The data order is a function of (seed, epoch) and the heads' noise is drawn after reseeding torch with
  (seed, rank, step), so ``resume=True`` continues a killed run from its last checkpoint to the same
  weights as an uninterrupted run on CPU.
* Checkpoints are folders written under a temporary name and renamed into place; ``latest`` (a one-line
  file replaced atomically) names the newest complete one.
* ``finish_by`` (a wall-clock time) stops a run that, at its own pace, would end after it: checked once its
  first steps are timed and again after each evaluation; the run's checkpoint is written before it stops.
* Under ``torchrun`` the model is wrapped in DistributedDataParallel; each rank takes its share of every
  global batch, the normaliser is fitted from the same data on every rank, and only rank 0 writes.
"""

from __future__ import annotations

import copy
import dataclasses
import gc
import json
import math
import os
import shutil
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.distributed as dist

from bridgepolicy.bf16 import bf16_emulated, bf16_products
from bridgepolicy.configs import Range, from_dict, read_json, to_dict, validate
from bridgepolicy.data.dataset import (
    Demonstrations, WindowDataset, WindowSource, data_shapes, load_dataset, split_episodes,
)
from bridgepolicy.policies import Policy, make_policy, reads_images
from bridgepolicy.policies.base import load_policy


@dataclass
class EvalSettings:
    every_steps: int = 0  # periodic evaluation during training; 0 = only the final one
    every_epochs: int = 0  # the same in epochs (the paper: every 200 epochs); used when every_steps is 0
    episodes: int = 20
    n_envs: int = 10
    seed: int = 100_000  # evaluation seeds are seed, seed + 1, ...; demonstrations use 0, 1, ...
    final: bool = True
    gifs: int = 0  # rollouts of the final evaluation saved as GIF
    env: dict = field(default_factory=dict)  # environment config overrides (task and cloud come from the dataset)

    LIMITS: ClassVar[dict[str, Range]] = {"every_steps": Range(0), "every_epochs": Range(0), "episodes": Range(1),
                                          "n_envs": Range(1), "gifs": Range(0)}

    def __post_init__(self) -> None:
        validate(self)


PRECISIONS = ("fp32", "bf16", "bf16-encoders")


@dataclass
class TrainConfig:
    dataset: str = ""
    head: str = "bridge"
    policy: dict = field(default_factory=dict)  # overrides of the head's config, e.g. {"unet": "paper"}
    steps: int = 1000  # gradient steps (ignored when epochs is set)
    epochs: int | None = None
    batch_size: int = 64  # global batch, split across ranks
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    val_ratio: float = 0.0  # episodes held out; their loss is logged as val/loss at every checkpoint
    grad_clip: float = 0.0  # clip the global gradient norm to this (0: off); logged as grad_norm
    seed: int = 0
    out: str = "outputs/train"
    log_every: int = 10
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    threads: int = 2  # torch intra-op threads per process (0: leave torch's default)
    device: str = "cpu"
    # "bf16": forward and loss under torch.autocast(bfloat16); weights, optimiser, EMA and evaluation stay
    # float32. Faster where the hardware has bf16 matrix units (recent GPUs, AMX CPUs). "bf16-encoders": the
    # same with the U-Net in float32 (the observation encoders, the aligner and the loss under autocast):
    # the faster of the two on this project's CPU. "fp32" is the default and what cpu8 used.
    precision: str = "fp32"
    # AdamW's fused kernel (torch.optim.AdamW(fused=True)): one pass over all weights instead of a loop over
    # tensors, 3-4x cheaper on CPU; it rounds differently, so runs with and without it differ in the last bits.
    fused_adamw: bool = False
    progress: bool = True
    eval: EvalSettings = field(default_factory=EvalSettings)

    CHOICES: ClassVar[dict[str, tuple]] = {"precision": PRECISIONS}
    LIMITS: ClassVar[dict[str, Range]] = {
        "steps": Range(1), "epochs": Range(1), "batch_size": Range(1), "lr": Range(0, open_low=True),
        "weight_decay": Range(0), "warmup_steps": Range(0), "ema_power": Range(0, open_low=True),
        "ema_max_decay": Range(0, 1), "val_ratio": Range(0, 1, open_high=True), "grad_clip": Range(0),
        "log_every": Range(1), "checkpoint_every": Range(1), "keep_checkpoints": Range(1), "threads": Range(0),
    }

    def __post_init__(self) -> None:
        if isinstance(self.eval, dict):
            self.eval = from_dict(EvalSettings, self.eval, "eval")
        validate(self)


# Every hyperparameter of a preset in one place. `paper` is the paper's simulation table (Table 9) with
# DP3's optimiser, warmup and EMA; `cpu` is a budget two cores carry in minutes.
PRESETS: dict[str, dict[str, Any]] = {
    # The cloud size comes from the dataset. For CPU runs collect 256 points (`bridgepolicy run` does):
    # the point encoder is most of a step's cost (0.19 s per step at 256 points against 0.42 s at 512
    # for the diffusion head, batch 64, two cores).
    "cpu": dict(steps=1000, batch_size=64, lr=1e-4, warmup_steps=100, checkpoint_every=250,
                policy=dict(unet="cpu")),
    "paper": dict(epochs=3000, batch_size=256, lr=1e-4, weight_decay=1e-6, warmup_steps=500, checkpoint_every=5000,
                  policy=dict(unet="paper", horizon=8, n_obs_steps=2, n_action_steps=4),
                  eval=dict(every_epochs=200, episodes=20)),
}


def preset(name: str, **overrides: Any) -> TrainConfig:
    """A preset's TrainConfig with overrides; nested dicts (policy, eval) merge into the preset's."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    merged = copy.deepcopy(PRESETS[name])
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return from_dict(TrainConfig, merged)


@dataclass
class TrainResult:
    out: Path
    policy: Policy  # the EMA policy (the one evaluated)
    steps: int
    seconds: float
    history: list[dict[str, float]]
    evaluations: list[dict[str, Any]]
    final_eval: dict[str, Any] | None
    summary: dict[str, Any]  # what summary.json holds (empty on ranks other than 0)


def resolve_device(name: str) -> torch.device:
    """A torch device from a name ("cpu", "cuda", "cuda:1", "auto": CUDA if there is one), refusing one that
    this torch cannot use, with the reason."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"device must be cpu, cuda, cuda:N or auto, got {name!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device={name!r}, but this torch ({torch.__version__}) sees no CUDA device: use "
                             "device=cpu (or auto)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device={name!r}, but this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif device.type != "cpu":
        raise ValueError(f"device must be cpu, cuda, cuda:N or auto, got {name!r}")
    return device


# -- distributed --------------------------------------------------------------------------------------
def _world_size() -> int:
    """The number of processes this run trains with, known before a process group is made: the group's, or
    torchrun's WORLD_SIZE."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return int(os.environ.get("WORLD_SIZE", 1))


def _rank() -> int:
    """This process's rank, known before a process group is made: the group's, or torchrun's RANK."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank()
    return int(os.environ.get("RANK", 0))


def _dist_setup() -> tuple[int, int, bool]:
    """(rank, world size, whether this call made the process group: then its caller destroys it when done)."""
    made = not dist.is_initialized() and _world_size() > 1
    if made:
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), made
    return 0, 1, False


def batch_indices(n: int, batch_size: int, seed: int, epoch: int, rank: int = 0, world: int = 1) -> np.ndarray:
    """This rank's windows for each global batch of an epoch: (batches, batch_size // world).

    The permutation depends only on (seed, epoch); global batch b is perm[b * B : (b + 1) * B] and rank r
    takes its r-th contiguous share. The last incomplete batch is dropped.
    """
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    n_batches = n // batch_size
    per_rank = batch_size // world
    return perm[: n_batches * batch_size].reshape(n_batches, world, per_rank)[:, rank]


# -- checkpoints --------------------------------------------------------------------------------------
STATE_NAME, LATEST_NAME = "training_state.pt", "latest"


def _write_checkpoint(ckpt_dir: Path, step: int, state: dict, ema_policy: Policy, config: TrainConfig) -> Path:
    final = ckpt_dir / f"step_{step:07d}"
    tmp = ckpt_dir / f".tmp_step_{step:07d}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    torch.save(state, tmp / STATE_NAME)
    ema_policy.save_pretrained(tmp / "policy")
    (tmp / "train_config.json").write_text(json.dumps(to_dict(config), indent=2))
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    latest_tmp = ckpt_dir / f".{LATEST_NAME}.tmp"
    latest_tmp.write_text(final.name + "\n")
    os.replace(latest_tmp, ckpt_dir / LATEST_NAME)
    return final


def complete_checkpoints(out: str | os.PathLike) -> list[Path]:
    """A run folder's checkpoints that hold everything a resume reads, oldest first."""
    found = []
    for p in (Path(out) / "checkpoints").glob("step_*"):
        if p.name.removeprefix("step_").isdigit() and all(
                (p / f).is_file() for f in (STATE_NAME, "policy/config.json", "policy/model.safetensors")):
            found.append(p)
    return sorted(found, key=lambda p: int(p.name.removeprefix("step_")))


def latest_checkpoint(out: str | os.PathLike) -> Path | None:
    """The newest complete checkpoint of a run folder, or None. ``latest`` names it; if that file is missing,
    unreadable or names anything else, the newest complete checkpoint is used all the same, with a warning."""
    complete = complete_checkpoints(out)
    if not complete:
        return None
    pointer = Path(out) / "checkpoints" / LATEST_NAME
    try:
        named = pointer.read_text().strip()
    except (OSError, UnicodeDecodeError):
        named = None
    newest = complete[-1]
    if named != newest.name:
        said = "is missing or unreadable" if named is None else f"names {named!r}"
        warnings.warn(f"{pointer} {said}: resuming from the newest complete checkpoint, {newest.name}", stacklevel=2)
    return newest


def _prune(ckpt_dir: Path, keep: int, current: Path) -> None:
    """Delete all but the newest ``keep`` checkpoints; never ``current``, the one just written."""
    done = complete_checkpoints(ckpt_dir.parent)
    for p in done[:-keep] if keep > 0 else []:
        if p != current:
            shutil.rmtree(p, ignore_errors=True)


RUN_FILES = ("checkpoints", "policy", "eval", "evals", "tensorboard", "metrics.jsonl", "train_config.json",
             "summary.json")  # what train() writes into a run folder


def _run_held(out: Path) -> str | None:
    """What of a training run the folder holds, in words (None: nothing)."""
    if ckpts := complete_checkpoints(out):
        return f"checkpoints up to {ckpts[-1].name}"
    if (out / "policy" / "config.json").is_file():
        return "a trained policy"
    return "a run's config" if (out / "train_config.json").is_file() else None


def _clear_run(out: Path) -> None:
    """Remove what an earlier run wrote into ``out`` (only the names train() writes; anything else stays)."""
    for name in RUN_FILES:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


# -- the loop -----------------------------------------------------------------------------------------
def build_policy(config: TrainConfig, shapes: dict[str, int]) -> Policy:
    """The head's policy with the data's shapes; a shape the config fixes must match the data (the cloud
    may hold more points than the policy's n_points, never fewer without saying so)."""
    overrides = dict(config.policy)
    shapes = dict(shapes)
    image_size = shapes.pop("image_size", None)
    for key, value in shapes.items():
        if key in overrides and key != "n_points" and overrides[key] != value:
            raise ValueError(f"config sets {key}={overrides[key]} but the data ({config.dataset or 'in memory'}) "
                             f"has {key}={value}")
    overrides.setdefault("n_points", shapes["n_points"])
    overrides.update({k: v for k, v in shapes.items() if k != "n_points"})
    if image_size is not None and reads_images(config.head):
        # the image encoder takes the data's image size (its crop must fit inside it)
        overrides["image_encoder"] = {"image_size": list(image_size), **overrides.get("image_encoder", {})}
    return make_policy(config.head, **overrides)


def _windows(config: TrainConfig, data: Demonstrations | WindowSource, policy: Policy
             ) -> tuple[WindowSource, WindowSource | None]:
    """(training windows, held-out windows or None), cut as the policy's config says."""
    if not isinstance(data, Demonstrations):
        if config.val_ratio:
            raise ValueError("val_ratio needs episodes to hold out: pass a Demonstrations dataset")
        windows = policy.config.windows
        have = {k: getattr(data, k, None) for k in ("horizon", "n_obs_steps")}
        if any(have[k] is not None and have[k] != windows[k] for k in have):
            raise ValueError(f"the in-memory windows have {have}, the {config.head} policy reads {windows}")
        return data, None
    train_eps, val_eps = split_episodes(data.n_episodes, config.val_ratio, config.seed)
    keys = policy.observation_keys
    val = WindowDataset(data, episodes=val_eps, keys=keys, **policy.config.windows) if len(val_eps) else None
    return WindowDataset(data, episodes=train_eps, keys=keys, **policy.config.windows), val


PACE_FROM, PACE_STEPS = 5, 20  # finish_by's first look: the pace of steps 6-25 of a run (the first warm up)


class WouldOverrun(RuntimeError):
    """``train(finish_by=...)`` stopped a run that, at its pace so far, would end after ``finish_by``. The
    checkpoint of the step it stopped at is written: ``resume=True`` continues from there."""

    def __init__(self, step: int, total: int, needs_seconds: float, left_seconds: float):
        self.step, self.total, self.needs_seconds, self.left_seconds = step, total, needs_seconds, left_seconds
        super().__init__(f"stopped at step {step} of {total}: at this run's pace the rest would take about "
                         f"{needs_seconds / 60:.1f} min and {max(left_seconds, 0) / 60:.1f} min are left")


def seconds_to_finish(step: int, total: int, seconds_per_step: float, evals_left: int,
                      seconds_per_eval: float | None) -> float:
    """The rest of a run at its pace: the steps left, and the evaluations left (the periodic ones and the
    final one) at what one took so far (nothing for them before one has run)."""
    return (total - step) * seconds_per_step + evals_left * (seconds_per_eval or 0.0)


def evaluations_left(step: int, total: int, eval_every: int, final: bool) -> int:
    """The periodic evaluations after ``step`` (every ``eval_every`` steps, none at ``total``) and the final one."""
    periodic = ((total - 1) // eval_every - step // eval_every) if eval_every and step < total else 0
    return max(periodic, 0) + int(final)


class _Pace:
    """``finish_by``'s clock: times the steps from ``start_step + PACE_FROM``, evaluations left out, and says after
    a step whether the run would end after ``finish_by`` (at the first look, ``PACE_STEPS`` steps later, and after
    each periodic evaluation)."""

    def __init__(self, finish_by: float, start_step: int, total: int, eval_every: int, final_eval: bool):
        self.finish_by, self.start_step, self.total = finish_by, start_step, total
        self.eval_every, self.final_eval = eval_every, final_eval
        self.t0 = self.evals_at_t0 = None

    def overrun(self, step: int, eval_seconds: float, evals: int, evaluated: bool) -> WouldOverrun | None:
        """After ``step``: ``eval_seconds`` the periodic evaluations of this run took so far (``evals`` of them),
        ``evaluated`` whether one ran at this step."""
        run = step - self.start_step
        if run == PACE_FROM:
            self.t0, self.evals_at_t0 = time.perf_counter(), eval_seconds
        if self.t0 is None or step >= self.total or not (run == PACE_FROM + PACE_STEPS or evaluated):
            return None
        pace = (time.perf_counter() - self.t0 - (eval_seconds - self.evals_at_t0)) / (run - PACE_FROM)
        needs = seconds_to_finish(step, self.total, pace,
                                  evaluations_left(step, self.total, self.eval_every, self.final_eval),
                                  eval_seconds / evals if evals else None)
        left = self.finish_by - time.time()
        return WouldOverrun(step, self.total, needs, left) if needs > left else None


def train(config: TrainConfig, resume: bool = False, data: Demonstrations | WindowSource | None = None,
          overwrite: bool = False, finish_by: float | None = None) -> TrainResult:
    """Train ``config.head`` on ``config.dataset`` (or on ``data`` in memory: a ``Demonstrations`` or any
    window source with ``len``, ``batch(indices)`` and ``normalizer_stats()``); returns the EMA policy.

    ``resume`` continues the run in ``config.out`` from its newest complete checkpoint (a new run if it has
    none). Without it, a folder that holds another run is refused unless ``overwrite`` says to replace it.

    ``finish_by`` (a ``time.time()``) raises ``WouldOverrun`` once the run's pace says that it would end later:
    after its first ``PACE_FROM + PACE_STEPS`` steps and after each periodic evaluation (single process only)."""
    from tqdm import tqdm

    out = Path(config.out)
    if not resume and (held := _run_held(out)):
        if not overwrite:
            raise FileExistsError(f"{out} holds another run ({held}); continue it with resume=True (--resume) or "
                                  "replace it with overwrite=True (--overwrite)")
        if _rank() == 0:
            _clear_run(out)

    # Whatever can refuse the run from its inputs (the arguments, the data, a run folder of another config)
    # does so before a process group is made: a group left to the interpreter's exit can abort the process.
    world, rank = _world_size(), _rank()
    if finish_by is not None and world > 1:
        raise ValueError(f"finish_by is for a single process, got {world} (each would judge its own pace)")
    if config.batch_size % world:
        raise ValueError(f"batch_size {config.batch_size} must be divisible by the number of processes {world}")
    ckpt = latest_checkpoint(out) if resume else None  # looked up once: a damaged pointer warns once
    if ckpt is not None:
        _check_same_run(out, config)
    if config.threads:
        torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    ckpt_dir = out / "checkpoints"

    demos = load_dataset(config.dataset) if data is None else data
    attrs = getattr(demos, "attrs", {})
    simulated = "env" in attrs or "task" in attrs or "task" in config.eval.env
    if not simulated and (config.eval.final or config.eval.every_steps or config.eval.every_epochs):
        if rank == 0:
            print(f"train: {config.dataset or 'the data'} records no simulator task (recorded on a robot?): no "
                  "evaluations; set eval.env.task to evaluate in a simulator", flush=True)
        config = dataclasses.replace(
            config, eval=dataclasses.replace(config.eval, final=False, every_steps=0, every_epochs=0))
    torch.manual_seed(config.seed)  # identical initial weights on every rank
    policy = build_policy(config, data_shapes(demos))
    dataset, val_dataset = _windows(config, demos, policy)
    policy.fit_normalizer(dataset.normalizer_stats())
    if len(dataset) < config.batch_size:
        raise ValueError(f"the dataset has {len(dataset)} training windows, fewer than batch_size {config.batch_size}")

    rank, world, made_group = _dist_setup()
    policy.to(device)
    steps_per_epoch = len(dataset) // config.batch_size
    total = config.epochs * steps_per_epoch if config.epochs else config.steps
    eval_every = config.eval.every_steps or config.eval.every_epochs * steps_per_epoch

    if rank == 0 and bf16_emulated(config.precision, device.type):
        warnings.warn(f"precision={config.precision} on a CPU without bfloat16 units (no AVX512-BF16, no AMX): "
                      "autocast's products run as float32 kernels on bf16 inputs (the same arithmetic, "
                      "bridgepolicy.bf16), so it is no faster than fp32 here (docs/performance.md)", stacklevel=2)
    if policy.unet is not None:
        policy.unet.autocast = config.precision != "bf16-encoders"
    opt = torch.optim.AdamW(policy.parameters(), lr=config.lr, betas=config.betas, weight_decay=config.weight_decay,
                            **({"fused": True} if config.fused_adamw else {}))
    from diffusers.optimization import get_scheduler
    from diffusers.training_utils import EMAModel

    sched = get_scheduler("cosine", opt, num_warmup_steps=config.warmup_steps, num_training_steps=total)
    ema = EMAModel(policy.parameters(), decay=config.ema_max_decay, use_ema_warmup=True, power=config.ema_power)

    step, history, evaluations = 0, [], []
    if ckpt is not None:
        step, history, evaluations = _restore(ckpt, policy, opt, sched, ema)
    start_step = step

    model = policy
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(policy, find_unused_parameters=True)
    writer = _Logger(out, enabled=rank == 0, resume_at=step)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(to_dict(config), indent=2))
    bar = tqdm(total=total, initial=step, desc=f"train {config.head}", disable=not (config.progress and rank == 0))
    t0 = time.perf_counter()
    eval_seconds = 0.0  # periodic evaluations, kept out of the training time
    evals_this_run = 0
    pace = None if finish_by is None else _Pace(finish_by, start_step, total, eval_every, config.eval.final)
    epoch_order = None

    def save() -> None:
        if rank == 0:
            if val_dataset is not None:
                writer.log({"step": step, "val/loss": validation_loss(policy, val_dataset, config, device)})
            state = {
                "step": step, "model": policy.state_dict(), "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(), "ema": ema.state_dict(), "history": history,
                "evaluations": evaluations,
            }
            written = _write_checkpoint(ckpt_dir, step, state, _ema_policy(policy, ema, config), config)
            _prune(ckpt_dir, config.keep_checkpoints, written)
        if world > 1:
            dist.barrier()

    policy.train()
    while step < total:
        epoch, pos = divmod(step, steps_per_epoch)
        if pos == 0 or epoch_order is None:
            epoch_order = batch_indices(len(dataset), config.batch_size, config.seed, epoch, rank, world)
        batch = {k: v.to(device) for k, v in dataset.batch(epoch_order[pos]).items()}
        torch.manual_seed(_noise_seed(config.seed, rank, step))  # the heads' t and noise for this step
        policy.on_train_step(step, total)
        metrics = training_step(model, batch, opt, config.precision != "fp32", config.grad_clip)
        sched.step()
        if config.ema:
            ema.step(policy.parameters())
        step += 1
        history.append({"step": step, "epoch": epoch, "lr": sched.get_last_lr()[0], **metrics})
        bar.update(1)
        periodic = eval_every and step % eval_every == 0 and step < total
        if step % config.log_every == 0 or step == total or periodic or step % config.checkpoint_every == 0:
            _read_metrics(history)  # the device is asked for the metrics of the last steps at once
            if step % config.log_every == 0 or step == total:
                writer.log(history[-1])
            bar.set_postfix(loss=f"{history[-1]['loss']:.4f}", epoch=epoch)
        if periodic and rank == 0:
            t_eval = time.perf_counter()
            ev = _evaluate(config, attrs, _ema_policy(policy, ema, config), out / "evals" / f"step_{step:07d}", gifs=0)
            evaluations.append({"step": step, "success_rate": ev["success_rate"]})
            writer.log({"step": step, "eval/success_rate": ev["success_rate"]})
            policy.train()
            eval_seconds += time.perf_counter() - t_eval
            evals_this_run += 1
        saved = step % config.checkpoint_every == 0 or step == total
        if saved:
            save()
        if pace is not None and (late := pace.overrun(step, eval_seconds, evals_this_run, bool(periodic))):
            if not saved:
                save()
            bar.close()
            writer.close()
            raise late
    bar.close()
    seconds = time.perf_counter() - t0 - eval_seconds
    final_policy = _ema_policy(policy, ema, config).eval()
    if world > 1:
        _check_replicas_agree(final_policy)
    final_eval, summary = None, {}
    if rank == 0:
        final_policy.save_pretrained(out / "policy")
        (out / "policy" / "train_config.json").write_text(json.dumps(to_dict(config), indent=2))
        if config.eval.final:
            final_eval = _evaluate(config, attrs, final_policy, out / "eval", gifs=config.eval.gifs)
        summary = _summary(config, step, step - start_step, seconds, history, evaluations, final_eval, world)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    writer.close()
    if world > 1:
        # Every rank is done with the group before any takes it down, and DDP's reducer, which holds the
        # group, goes while the group is whole: a reducer freed after destroy_process_group hangs in gloo's
        # destructor, and a group left to the interpreter's exit can abort the process.
        dist.barrier()
        del model
        gc.collect()
    if made_group:
        dist.destroy_process_group()
    return TrainResult(out, final_policy, step, seconds, history, evaluations, final_eval, summary)


def training_step(model: torch.nn.Module, batch: dict[str, torch.Tensor], opt: torch.optim.Optimizer,
                  bf16: bool = False, grad_clip: float = 0.0) -> dict[str, torch.Tensor]:
    """The optimiser step of every head: forward and loss (under bfloat16 autocast when ``bf16``; weights and
    optimiser stay float32), backward, the gradient norm clipped to ``grad_clip`` when it is set, AdamW."""
    device_type = next(model.parameters()).device.type
    with bf16_products(device_type, enabled=bf16):
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
            loss, metrics = model(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
    if grad_clip:
        metrics["grad_norm"] = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip).detach()
    opt.step()
    return metrics


def _read_metrics(history: list[dict[str, Any]]) -> None:
    """Turn the tensor metrics of the newest history entries into floats, with one read of the device."""
    pending = []
    for row in reversed(history):
        keys = [k for k, v in row.items() if isinstance(v, torch.Tensor)]
        if not keys:
            break
        pending.append((row, keys))
    if not pending:
        return
    values = torch.stack([row[k].float().reshape(()) for row, keys in pending for k in keys]).tolist()
    i = 0
    for row, keys in pending:
        for k in keys:
            row[k] = values[i]
            i += 1


@torch.no_grad()
def validation_loss(policy: Policy, windows: WindowSource, config: TrainConfig, device: torch.device,
                    max_batches: int = 8) -> float:
    """The training loss of the online policy on held-out windows (up to ``max_batches`` batches in a fixed
    order, with fixed noise), so that successive values compare like with like."""
    was_training = policy.training
    policy.eval()
    order = np.random.default_rng([config.seed, 7]).permutation(len(windows))
    size = min(config.batch_size, len(windows))
    losses = []
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(config.seed)
        for b in range(min(max_batches, len(windows) // size)):
            batch = {k: v.to(device) for k, v in windows.batch(order[b * size : (b + 1) * size]).items()}
            losses.append(policy(batch)[0])
    policy.train(was_training)
    return float(torch.stack(losses).mean()) if losses else float("nan")


# Settings a resumed run may change: they do not alter what is trained.
RESUMABLE_CHANGES = {"progress", "log_every", "checkpoint_every", "keep_checkpoints", "threads", "device", "out"}


def _check_same_run(out: Path, config: TrainConfig) -> None:
    """Refuse to resume a run folder whose checkpoints come from another configuration."""
    saved = out / "train_config.json"
    if not saved.is_file():
        return
    def as_saved(c: TrainConfig) -> dict[str, Any]:  # tuples become lists, as in the file
        return json.loads(json.dumps(to_dict(c)))

    before, now = read_json(saved), as_saved(config)
    # a key that an older version did not write had its default then
    defaults = as_saved(TrainConfig())
    before = {k: before.get(k, defaults.get(k)) for k in set(before) | set(now)}
    changed = sorted(k for k in before if k not in RESUMABLE_CHANGES and before[k] != now.get(k))
    if changed:
        diff = ", ".join(f"{k}: {before[k]!r} -> {now.get(k)!r}" for k in changed)
        raise ValueError(f"{out} was trained with another config ({diff}); resume with the same config, "
                         "or train into another folder")


def _check_replicas_agree(policy: Policy) -> None:
    """Every rank must hold the same EMA weights and normaliser; compare them with rank 0's."""
    flat = torch.cat([t.detach().double().flatten().cpu() for t in policy.state_dict().values()])
    mine = torch.stack([flat.sum(), (flat * torch.arange(len(flat), dtype=torch.float64)).sum()])
    ref = mine.clone()
    dist.broadcast(ref, src=0)
    if not torch.equal(mine, ref):
        raise RuntimeError(f"rank {dist.get_rank()}: EMA weights or normaliser differ from rank 0's")


def _noise_seed(seed: int, rank: int, step: int) -> int:
    return (seed * 1_000_003 + rank * 7_919 + step) % (2**63)


def _ema_policy(policy: Policy, ema, config: TrainConfig) -> Policy:
    """A copy of the policy holding the EMA weights of every module inference uses."""
    copied = copy.deepcopy(policy)
    if config.ema:
        ema.copy_to(copied.parameters())
    return copied


def _restore(ckpt: Path, policy, opt, sched, ema) -> tuple[int, list, list]:
    try:
        state = torch.load(ckpt / STATE_NAME, weights_only=True)
    except Exception as e:  # a truncated or damaged file: refuse, rather than start over and prune
        raise ValueError(f"{ckpt / STATE_NAME} cannot be read ({type(e).__name__}: {e}); delete {ckpt} to resume from "
                         "the checkpoint before it, or start over with --overwrite") from None
    try:
        policy.load_state_dict(state["model"])
    except RuntimeError as e:
        raise ValueError(f"{ckpt} was trained with another config or data shape than this run: {e}") from None
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    ema.load_state_dict(state["ema"])
    return int(state["step"]), list(state["history"]), list(state["evaluations"])


def _evaluate(config: TrainConfig, attrs: dict[str, Any], policy: Policy, out: Path, gifs: int) -> dict[str, Any]:
    from bridgepolicy.evaluate import env_config_for, evaluate

    env_cfg = env_config_for(attrs, config.eval.env)
    result = evaluate(
        policy, env_cfg, episodes=config.eval.episodes, n_envs=config.eval.n_envs, seed=config.eval.seed,
        gifs=gifs, out=out, progress=config.progress,
    )
    return result


def _summary(config, steps, steps_this_run, seconds, history, evaluations, final_eval, world) -> dict[str, Any]:
    rates = sorted((e["success_rate"] for e in evaluations), reverse=True)
    if final_eval is not None:
        rates_all = sorted(rates + [final_eval["success_rate"]], reverse=True)
    else:
        rates_all = rates
    return {
        "head": config.head,
        "dataset": config.dataset,
        "steps": steps,
        "steps_this_run": steps_this_run,  # fewer than steps when the run resumed from a checkpoint
        "processes": world,
        "train_seconds": round(seconds, 1),
        "seconds_per_step": round(seconds / max(steps_this_run, 1), 4),
        "final_loss": history[-1]["loss"] if history else None,
        "final_success_rate": final_eval["success_rate"] if final_eval else None,
        "final_success_ci95": final_eval["ci95"] if final_eval else None,
        "evaluations": evaluations,
        # the paper's protocol: the mean of the 5 best evaluations (optimistically biased)
        "best5_success_rate": float(np.mean(rates_all[:5])) if rates_all else None,
    }


def _logged_step(line: str) -> float:
    """The step of a metrics.jsonl line (inf for a line that does not parse: a write cut off by a kill)."""
    try:
        return float(json.loads(line)["step"])
    except (ValueError, KeyError, TypeError):
        return math.inf


class _Logger:
    """Metrics to metrics.jsonl and TensorBoard (rank 0 only)."""

    def __init__(self, out: Path, enabled: bool, resume_at: int = 0):
        """``resume_at``: the step of the checkpoint a resumed run starts from; what was logged after it (by
        the run that was killed) is dropped, so that the logs end where the checkpoint ends."""
        self.enabled = enabled
        self.tb = None
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        path = out / "metrics.jsonl"
        if resume_at and path.is_file():
            kept = [line for line in path.read_text().splitlines(keepends=True) if _logged_step(line) <= resume_at]
            tmp = path.with_name(".metrics.jsonl.tmp")
            tmp.write_text("".join(kept))
            os.replace(tmp, path)
        self.file = open(path, "a" if resume_at else "w")
        try:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step: TensorBoard drops the events of later steps that the killed run wrote
            self.tb = SummaryWriter(str(out / "tensorboard"), purge_step=resume_at + 1 if resume_at else None)
        except ImportError:  # tensorboard is optional at run time
            self.tb = None

    def log(self, metrics: dict[str, Any]) -> None:
        if not self.enabled:
            return
        self.file.write(json.dumps(metrics) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in metrics.items():
                if k != "step" and isinstance(v, (int, float)) and math.isfinite(v):
                    self.tb.add_scalar(k, v, metrics["step"])

    def close(self) -> None:
        if self.enabled:
            self.file.close()
            if self.tb is not None:
                self.tb.close()


def load_trained(path: str | os.PathLike) -> Policy:
    """A policy from a run folder (its final policy), a checkpoint folder, or a policy folder."""
    path = Path(path)
    for candidate in (path / "policy", path):
        if (candidate / "config.json").is_file():
            return load_policy(candidate)
    ckpt = latest_checkpoint(path)
    if ckpt is not None:
        return load_policy(ckpt / "policy")
    raise FileNotFoundError(f"{path} holds no policy: expected a run folder, a checkpoint or a policy folder")
