"""Benchmark suites: every (task, method, seed) cell collected, trained, evaluated and stored as JSON.

    bridgepolicy bench --suite cpu8 [--shard 0/3] [--sweep policy.lam=0.118,0.196,0.275]
    bridgepolicy bench-report --suite cpu8

A cell's result file is written once the cell is complete (atomically), and a cell whose file exists is
skipped, so a suite runs piece by piece, and machines that take disjoint shares (``--shard i/n``) only
need their result folders merged. Demonstrations are collected once per task and reused by every method
and seed, so every head sees the same data.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import difflib
import functools
import importlib.metadata
import json
import multiprocessing
import os
import statistics
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridgepolicy.configs import set_dotted

if TYPE_CHECKING:
    from bridgepolicy.train import TrainConfig

# A method is a head plus the overrides that make it the paper's baseline. Everything else is shared.
METHODS: dict[str, dict[str, Any]] = {
    "BridgePolicy": {"head": "bridge"},
    "DP3": {"head": "diffusion"},
    "Simple DP3": {"head": "diffusion", "policy": {"unet": "simple"}},
    "FlowPolicy": {"head": "flow"},
    "Regression": {"head": "regression"},
    # the paper's Table 5: DP3's head and the regression head with BridgePolicy's aligner (z_obs in the condition)
    "DP3+aligner": {"head": "diffusion-aligned"},
    "Regression+aligner": {"head": "regression-aligned"},
    "VITA": {"head": "vita"},
    "DP": {"head": "dp"},  # Diffusion Policy on RGB images: DP3's head and U-Net, a ResNet-18 for the cloud
}

# Sweep keys that choose the demonstrations rather than the training config: the suite's fields of that name,
# and ``env.FIELD``: a field of the environment the demonstrations are collected in (and the policy evaluated
# in, since evaluation takes its environment from the dataset), e.g. ``env.arm_in_state=true`` on Adroit.
DATA_KEYS = ("episodes", "n_points")
ENV_PREFIX = "env."


def is_data_key(key: str) -> bool:
    return key in DATA_KEYS or key.startswith(ENV_PREFIX)


@dataclass(frozen=True)
class Cell:
    task: str
    method: str
    seed: int
    sweep: tuple[tuple[str, Any], ...] = ()
    label: str = ""  # names the sweep in the id (``pick-place__BridgePolicy__seed0__concat``); default: k=v
    eval_only: bool = False  # evaluates the trained policy of ``source`` with the sweep's policy values

    @property
    def id(self) -> str:
        if self.label:
            return f"{self.base_id}__{self.label}"
        return self.base_id + "".join(f"__{k}={v}" for k, v in self.sweep)

    @property
    def source(self) -> "Cell":
        """The trained cell an evaluation-only cell evaluates (the same task, method and seed, unswept)."""
        return Cell(self.task, self.method, self.seed)

    @property
    def base_id(self) -> str:
        """The id without the sweep's values: the suite's cell that this one varies."""
        return f"{self.task}__{self.method.replace(' ', '_')}__seed{self.seed}"


@dataclass
class Suite:
    name: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: int = 10  # demonstrations per task
    n_points: int = 256
    preset: str = "cpu"
    train: dict = field(default_factory=dict)  # TrainConfig overrides shared by every cell
    description: str = ""
    kind: str = "table"  # "table": the paper's per-task tables; "curve": success against training steps;
    # "ablation": the axes of bridgepolicy.ablations
    budget_note: str = ""  # where the report points for the reason behind the budget
    tuned: dict = field(default_factory=dict)  # method -> the sweep its cells train on (``ADROIT_TUNED``)
    tuning: str = ""  # for the report: the settings tuned on its tasks, and why
    plan: tuple["Cell", ...] = ()  # the cells, when they are not tasks x methods x seeds
    folder: str = ""  # results/FOLDER and runs/FOLDER (default: the name); suites that share cells share one
    axes: tuple = ()  # an ablation suite's report: the axes (bridgepolicy.ablations.Axis) it has a table for

    @property
    def results_folder(self) -> str:
        return self.folder or self.name


PAPER_COMPARISON = ("BridgePolicy", "DP3", "Simple DP3", "FlowPolicy")  # the heads of the paper's Table 1 ...
TABLE1_METHODS = (*PAPER_COMPARISON, "DP", "VITA")  # ... and its two other baselines, DP on images and VITA


# The fast path on a CPU (docs/performance.md): bf16 autocast but for the U-Net, AdamW's fused kernel, and one
# thread per cell, so that the bench runs as many cells at once as there are cores. The ablations train on it;
# cpu8, its learning curves and adroit3 train in float32 on two threads, one cell at a time.
FAST_PATH: dict[str, Any] = dict(precision="bf16-encoders", fused_adamw=True, threads=1)


def _cpu_protocol(steps: int, eval_every: int, fast: bool = True) -> dict[str, Any]:
    """cpu8's training overrides: batch 64, evaluations of 20 seeded episodes in 10 lockstep envs; on the
    fast path unless ``fast`` is False."""
    return dict(steps=steps, batch_size=64, eval=dict(every_steps=eval_every, episodes=20, n_envs=10),
                **(FAST_PATH if fast else {}))


def _curve(name: str, task: str, steps: int, description: str, methods: tuple[str, ...] = PAPER_COMPARISON,
           eval_every: int = 500) -> Suite:
    """The cpu8 protocol (in float32, as cpu8) on one task, one seed, evaluated every ``eval_every`` steps."""
    return Suite(name=name, tasks=(task,), methods=methods, seeds=(0,), kind="curve",
                 train=_cpu_protocol(steps, eval_every=eval_every, fast=False),
                 description=description)


CPU8_TASKS = ("door-open", "dial-turn", "coffee-pull", "sweep-into", "assembly", "pick-place", "stick-pull",
              "pick-place-wall")
ADROIT_TASKS = ("adroit-hammer", "adroit-door", "adroit-pen")  # the paper's order
# Settings tuned on Adroit's own tasks, as sweeps by method: BridgePolicy's L_DB in L2 instead of the paper's L1,
# the one setting of the ablations that beats its default outside the seed spread (the L1/L2 axis on Adroit's door
# and pen, docs/ablations.md, where DP3 had the matching sweep of its own loss). Adroit's table and ablations train
# with them, and their cell ids name them; MetaWorld's keep the library's defaults.
ADROIT_TUNED: dict[str, tuple[tuple[str, Any], ...]] = {"BridgePolicy": (("policy.loss", "l2"),)}


SUITES: dict[str, Suite] = {
    "cpu8": Suite(
        name="cpu8",
        tasks=CPU8_TASKS,
        methods=TABLE1_METHODS,
        seeds=(0, 1, 2),
        # 2000 steps, not 1000: at 1000 FlowPolicy was still under-trained (docs/learning-curve.md)
        train=_cpu_protocol(2000, eval_every=1000, fast=False),
        description="Two tasks from each difficulty group at CPU scale: 2000 steps, batch 64, 256 points, "
                    "evaluated at step 1000 and at the end (20 episodes each).",
        budget_note="why 2000 steps, and the first 12 cells run at 1000: [learning-curve.md](learning-curve.md) "
                    "(`bridgepolicy bench --suite curve`)",
    ),
    "cpu8-fast": Suite(
        name="cpu8-fast",
        tasks=CPU8_TASKS,
        methods=("BridgePolicy", "DP3"),
        seeds=(0,),
        train=_cpu_protocol(2000, eval_every=1000),
        description="cpu8's seed-0 cells of BridgePolicy and DP3 on the fast path (bf16 autocast but for the "
                    "U-Net, fused AdamW, one thread per cell, two cells at a time): the check that the fast "
                    "path gives cpu8's results (`benchmarks/equivalence.py`).",
    ),
    "curve": _curve("curve", "dial-turn", 3000,
                    "The learning curve behind cpu8's budget: the cpu8 protocol on dial-turn, trained for "
                    "3000 steps and evaluated every 500 (20 episodes each)."),
    "curve-stick-pull": _curve("curve-stick-pull", "stick-pull", 4000,
                               "Is 2000 steps enough on a harder task? The cpu8 protocol on stick-pull (Very "
                               "Hard), where FlowPolicy was still climbing at step 2000, trained for 4000 steps "
                               "and evaluated every 500 (20 episodes each)."),
    "curve-vita": _curve("curve-vita", "assembly", 6000,
                         "Does VITA under-fit for want of steps? On assembly, where cpu8's VITA reached 0.15 and "
                         "every U-Net head 1.00 (docs/heads.md), the cpu8 protocol for VITA trained for 6000 steps "
                         "and evaluated every 1000 (20 episodes each).", methods=("VITA",), eval_every=1000),
    "adroit3": Suite(
        name="adroit3",
        tasks=ADROIT_TASKS,
        methods=TABLE1_METHODS,
        seeds=(0, 1, 2),
        tuned=ADROIT_TUNED,
        # float32 as cpu8, not the fast path: the fast path's gain needs bf16 units, and without them it was then
        # 3.6x slower than float32 (docs/performance.md); no adroit3 cell had run when this was chosen
        train=_cpu_protocol(2000, eval_every=1000, fast=False),
        description="The paper's Adroit table at CPU scale: cpu8's protocol (10 demonstrations from the experts "
                    "made here: the door's and the hammer's scripts, the pen's PPO policy; 2000 steps, batch 64, 256 "
                    "points, float32, 20 evaluation episodes at step 1000 and at the end), for door, hammer and pen.",
        budget_note="the experts behind the demonstrations, and their success rates: [adroit.md](adroit.md)",
        tuning="BridgePolicy trains with the L2 loss (`policy.loss=l2`, which its cells' ids name), not the "
               "paper's L1 (`ADROIT_TUNED`): on the door and the pen, L2 beat L1 outside the seed spread in the L1/L2 "
               "ablation, where DP3 had the matching sweep of its loss ([ablations.md](ablations.md)); BridgePolicy's "
               "cells on L1, the table's until then, stay in the results folder (and git history) beside them",
    ),
    "smoke": Suite(
        name="smoke",
        tasks=("reach",),
        methods=("BridgePolicy", "DP3"),
        seeds=(0,),
        episodes=2,
        n_points=64,
        train=dict(steps=4, batch_size=16, warmup_steps=1, checkpoint_every=1000,
                   policy=dict(unet=dict(down_dims=[16, 32], step_embed_dim=16)),
                   eval=dict(episodes=2, n_envs=2, env=dict(max_episode_steps=30))),
        description="A seconds-long suite that exercises the machinery.",
    ),
}


def all_suites() -> dict[str, Suite]:
    """These suites and the ablation axes' (``bridgepolicy.ablations``, which builds on this module)."""
    from bridgepolicy import ablations

    return {**SUITES, **ablations.SUITES}


def get_suite(name: str) -> Suite:
    suites = all_suites()
    if name not in suites:
        raise ValueError(f"unknown suite {name!r}; expected one of {sorted(suites)}")
    return suites[name]


def cells(suite: Suite, sweep: dict[str, list[Any]] | None = None) -> list[Cell]:
    """Every cell of a suite: its ``plan``, or tasks x methods x seeds seed-major (a partial run holds whole
    comparisons of the first seeds), each method on its ``tuned`` sweep; ``sweep`` crosses them with config
    values."""
    grid: list[tuple[tuple[str, Any], ...]] = [()]
    for key, values in (sweep or {}).items():
        grid = [g + ((key, v),) for g in grid for v in values]
    base = list(suite.plan) or [Cell(t, m, s, suite.tuned.get(m, ())) for s in suite.seeds for t in suite.tasks
                                for m in suite.methods]
    return [dataclasses.replace(c, sweep=c.sweep + g, label="__".join([c.label, *(f"{k}={v}" for k, v in g)])
                                if c.label else "") for c in base for g in grid]


def only(all_cells: list[Cell], ids: list[str] | None) -> list[Cell]:
    """The cells named by id (``--cell door-open__BridgePolicy__seed0``; with a sweep, the id without its
    values names every swept variant, unless it is a cell's own id, as an ablation's default is); None keeps
    them all."""
    if not ids:
        return all_cells
    known = {c.id for c in all_cells} | {c.base_id for c in all_cells}
    unknown = [i for i in ids if i not in known]
    if unknown:
        close = difflib.get_close_matches(unknown[0], sorted(known), n=3)
        raise ValueError(f"no cell {unknown[0]!r} in this suite" + (f"; did you mean {', '.join(close)}?" if close else
                                                                  "; `bridgepolicy bench --list` names them"))
    exact = {c.id for c in all_cells} & set(ids)  # an id that is a cell's names that cell only
    return [c for c in all_cells if c.id in ids or (c.base_id in ids and c.base_id not in exact)]


def shard(all_cells: list[Cell], spec: str | None) -> list[Cell]:
    """'i/n': the cells whose position modulo n is i."""
    if not spec:
        return all_cells
    try:
        i, n = (int(x) for x in spec.split("/"))
        assert 0 <= i < n
    except (ValueError, AssertionError):
        raise ValueError(f"--shard must be I/N with 0 <= I < N, got {spec!r}") from None
    return [c for k, c in enumerate(all_cells) if k % n == i]


def _merge(base: dict, extra: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def cell_overrides(suite: Suite, cell: Cell) -> dict[str, Any]:
    if cell.method not in METHODS:
        raise ValueError(f"unknown method {cell.method!r}; expected one of {sorted(METHODS)}")
    method = copy.deepcopy(METHODS[cell.method])
    overrides = _merge(suite.train, method)
    for key, value in cell.sweep:
        if not is_data_key(key):
            set_dotted(overrides, key, value)
    overrides["seed"] = cell.seed
    return overrides


def cell_data(suite: Suite, cell: Cell) -> tuple[int, int]:
    """(demonstrations, points per cloud) of a cell: the suite's, or its sweep's ``episodes`` / ``n_points``."""
    values = {"episodes": suite.episodes, "n_points": suite.n_points, **{k: v for k, v in cell.sweep if k in DATA_KEYS}}
    for key, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{key} must be a whole number >= 1, got {value!r}")
    return values["episodes"], values["n_points"]


def cell_env(cell: Cell) -> dict[str, Any]:
    """The environment fields a cell's sweep sets (``env.arm_in_state=true`` -> ``{"arm_in_state": True}``)."""
    return {k.removeprefix(ENV_PREFIX): v for k, v in cell.sweep if k.startswith(ENV_PREFIX)}


def dataset_for(suite: Suite, task: str, data_dir: Path, episodes: int | None = None, n_points: int | None = None,
                images: bool = False, env: dict[str, Any] | None = None) -> Path:
    """The task's demonstrations (the suite's number and cloud size unless given), collected on first use
    (seeds 0, 1, ...; deterministic, so a smaller set is the start of a larger one). With ``images``, a copy
    collected from the same seeds that also stores the camera's RGB frames at Diffusion Policy's 84 x 84: its
    clouds, states and actions are those of the set without them (``Demonstrations.fingerprint``). ``env``
    sets fields of the environment they are collected in; the file's name lists them."""
    from bridgepolicy.data.collect import CollectConfig, collect
    from bridgepolicy.envs import registry
    from bridgepolicy.networks.images import DP_IMAGE_SIZE

    episodes, n_points, env = episodes or suite.episodes, n_points or suite.n_points, env or {}
    suffix = "".join(f"_{k}={v}" for k, v in sorted(env.items())) + (f"_img{DP_IMAGE_SIZE[0]}" if images else "")
    path = data_dir / f"{task}_{episodes}ep_{n_points}pts{suffix}.zarr"
    if not path.exists():
        fields = {**env, "task": task, "n_points": n_points, **({"rgb_size": DP_IMAGE_SIZE} if images else {})}
        config = registry.config_from_dict(fields)
        collect(CollectConfig(episodes=episodes, env=config, save_image=images), out=path, progress=False)
    return path


def reads_images(cell: Cell) -> bool:
    from bridgepolicy.policies import reads_images as head_reads_images

    return head_reads_images(METHODS[cell.method]["head"])


def cell_dataset(suite: Suite, cell: Cell, data_dir: Path) -> Path:
    return dataset_for(suite, cell.task, data_dir, *cell_data(suite, cell), images=reads_images(cell),
                       env=cell_env(cell))


def result_path(results_dir: Path, cell: Cell) -> Path:
    """A cell's result file; the cell is done when it exists."""
    return results_dir / f"{cell.id}.json"


def cell_config(suite: Suite, cell: Cell, data: Path | str = "", out: Path | str = "") -> "TrainConfig":
    """The TrainConfig a cell trains with."""
    from bridgepolicy.train import preset

    return preset(suite.preset, dataset=str(data), out=str(out), progress=False, **cell_overrides(suite, cell))


def run_cell(suite: Suite, cell: Cell, results_dir: Path, data_dir: Path, work_dir: Path, at_once: int = 1,
             write: bool = True, finish_by: float | None = None) -> dict[str, Any]:
    """Train and evaluate one cell and write its result file (unless ``write`` is False); ``at_once`` is how
    many cells share the machine meanwhile (recorded: a cell's seconds depend on it). An evaluation-only
    cell goes to ``run_eval_cell``. ``finish_by``: ``train``'s (its ``WouldOverrun`` passes through)."""
    from bridgepolicy.train import train

    if cell.eval_only:
        return run_eval_cell(suite, cell, results_dir, data_dir, work_dir, at_once, finish_by)
    t0, started = time.perf_counter(), time.time()
    data = cell_dataset(suite, cell, data_dir)
    config = cell_config(suite, cell, data, work_dir / cell.id)
    result = train(config, resume=True, finish_by=finish_by)
    summary = result.summary
    record = {
        **_cell_record(suite, cell, config, data),
        "evaluations": summary["evaluations"],
        "final_success_rate": summary["final_success_rate"],
        "final_success_ci95": summary["final_success_ci95"],
        "best5_success_rate": summary["best5_success_rate"],
        "train_seconds": summary["train_seconds"],
        "seconds_per_step": summary["seconds_per_step"],
        "steps_this_run": summary["steps_this_run"],  # cell_seconds covers only these when the cell resumed
        "cell_seconds": round(time.perf_counter() - t0, 1),
        "started_at": round(started, 1),  # Unix time, so that cells run side by side can be lined up
        "finished_at": round(time.time(), 1),
        "final_eval_seconds": result.final_eval["seconds"] if result.final_eval else None,
        **_provenance(at_once),
    }
    if write:
        _write_record(results_dir, cell, record)
    return record


def _cell_record(suite: Suite, cell: Cell, config: "TrainConfig", data: Path) -> dict[str, Any]:
    """What a cell is: its names, its config and its demonstrations."""
    from bridgepolicy.data.dataset import load_dataset

    episodes, n_points = cell_data(suite, cell)
    demos = load_dataset(data)
    # the clouds', states' and actions' fingerprint: the same for a set collected with images as without
    base = sorted(k for k in demos.data if k not in ("img", "depth"))
    return {
        "suite": suite.results_folder,
        "cell": cell.id,
        "task": cell.task,
        "method": cell.method,
        "seed": cell.seed,
        "sweep": dict(cell.sweep),
        **({"label": cell.label} if cell.label else {}),
        "config": dataclasses.asdict(config),
        "dataset": {"path": str(data), "episodes": episodes, "n_points": n_points, "sha256": demos.fingerprint(base),
                    **({"images_sha256": demos.fingerprint(["img"])} if "img" in demos.data else {})},
    }


def _provenance(at_once: int) -> dict[str, Any]:
    """The versions, commit and machine a record was made with (the CPU too: the fast path's speed, and the last
    bits of any result, depend on it)."""
    import torch

    return {"versions": _versions(), "git_commit": _git_commit(),
            "machine": {"cpus": os.cpu_count(), "threads": torch.get_num_threads(), "cells_at_once": at_once,
                        **this_cpu()}}


def this_cpu() -> dict[str, Any]:
    """This machine's CPU as a result file's ``machine`` names it: its model, its vendor, family, model and
    stepping numbers (``cpu_id``: a virtual machine's model name can hide which generation it is), torch's vector
    capability and whether it multiplies bfloat16 in hardware."""
    import torch

    from bridgepolicy.bf16 import cpu_has_bf16

    return {"cpu": cpu_model(), "cpu_id": cpu_id(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "bf16_units": cpu_has_bf16()}


@functools.cache
def _cpuinfo() -> dict[str, str]:
    """The first processor's fields in /proc/cpuinfo (empty where there is none); read once."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read().split("\n\n", 1)[0]
    except OSError:
        return {}
    fields = (line.partition(":") for line in text.splitlines())
    return {key.strip(): value.strip() for key, colon, value in fields if colon}


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux), or what the platform says."""
    import platform

    return _cpuinfo().get("model name") or platform.processor() or platform.machine()


def cpu_id() -> str:
    """The CPU's vendor, family, model and stepping ("AuthenticAMD 25/1/1"); "" where /proc/cpuinfo is absent."""
    info = _cpuinfo()
    if "cpu family" not in info:
        return ""
    return f"{info.get('vendor_id', '?')} {info['cpu family']}/{info.get('model', '?')}/{info.get('stepping', '?')}"


def _write_record(results_dir: Path, cell: Cell, record: dict[str, Any]) -> None:
    results_dir.mkdir(parents=True, exist_ok=True)
    tmp = results_dir / f".{cell.id}.json.tmp"
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, result_path(results_dir, cell))


def trained_policy(work_dir: Path, cell: Cell) -> Path:
    """Where a trained cell's final policy stays (evaluation-only cells load it from there)."""
    return work_dir / cell.id / "policy"


def needs_training(cell: Cell, work_dir: Path) -> bool:
    """Whether an evaluation-only cell's source must be trained (again) first: its policy is not there."""
    return not (trained_policy(work_dir, cell.source) / "model.safetensors").is_file()


def eval_values(cell: Cell) -> dict[str, Any]:
    """The policy config values an evaluation-only cell evaluates with (``policy.nfe=5`` -> ``{"nfe": 5}``)."""
    other = [k for k, _ in cell.sweep if not k.startswith("policy.") or "." in k.removeprefix("policy.")]
    if other:
        raise ValueError(f"an evaluation-only cell sets top-level policy values only (policy.KEY), got {other}")
    return {k.removeprefix("policy."): v for k, v in cell.sweep}


def run_eval_cell(suite: Suite, cell: Cell, results_dir: Path, data_dir: Path, work_dir: Path, at_once: int = 1,
                  finish_by: float | None = None) -> dict[str, Any]:
    """Evaluate the final policy of ``cell.source`` with the cell's policy values (``policy.nfe=5``, say) on
    the source's evaluation episodes, and write the cell's result file. A source whose policy is gone (a new
    machine) is trained again first; its result file, if any, is left as it is, and the record gives the final
    success of the policy it evaluated."""
    import torch

    from bridgepolicy.configs import from_dict, to_dict
    from bridgepolicy.data.dataset import load_dataset
    from bridgepolicy.evaluate import env_config_for, evaluate
    from bridgepolicy.policies import load_policy

    t0, started = time.perf_counter(), time.time()
    source = cell.source
    if needs_training(cell, work_dir):  # run_suite trains it beforehand; this is for a cell run on its own
        run_cell(suite, source, results_dir, data_dir, work_dir, at_once,
                 write=not result_path(results_dir, source).exists(), finish_by=finish_by)
    source_summary = json.loads((work_dir / source.id / "summary.json").read_text())
    data = cell_dataset(suite, source, data_dir)
    config = cell_config(suite, cell, data, work_dir / cell.id)
    if config.threads:  # as its source trained: cells run at once share the cores on these threads
        torch.set_num_threads(config.threads)
    policy = load_policy(trained_policy(work_dir, source))
    policy.config = from_dict(type(policy.config), {**to_dict(policy.config), **eval_values(cell)})
    ev = evaluate(policy, env_config_for(load_dataset(data).attrs, config.eval.env), episodes=config.eval.episodes,
                  n_envs=config.eval.n_envs, seed=config.eval.seed, out=work_dir / cell.id / "eval", progress=False)
    record = {
        **_cell_record(suite, cell, config, data),
        "evaluates": source.id,
        # the final success of the policy evaluated here, from its own run: the source's result file has the same
        # unless the policy was trained again (a new machine) and came out otherwise
        "source_policy_final_success_rate": source_summary["final_success_rate"],
        "evaluations": [],
        "final_success_rate": ev["success_rate"],
        "final_success_ci95": ev["ci95"],
        "best5_success_rate": None,  # one evaluation, of the final policy
        "steps_this_run": 0,  # no training: not a whole cell for the cost medians
        "cell_seconds": round(time.perf_counter() - t0, 1),
        "started_at": round(started, 1),
        "finished_at": round(time.time(), 1),
        "final_eval_seconds": ev["seconds"],
        **_provenance(at_once),
    }
    _write_record(results_dir, cell, record)
    return record


def check_configs(suite: Suite, todo: list[Cell]) -> list["TrainConfig"]:
    """Every cell's training config, its policy config built too, so that a bad value in the suite or its
    sweep is refused (with its cell) before any data is collected or any cell runs."""
    from bridgepolicy.envs import registry
    from bridgepolicy.policies import make_config

    configs = []
    for cell in todo:
        try:
            cell_data(suite, cell)
            if env := cell_env(cell):
                registry.config_from_dict({**env, "task": cell.task})
            if cell.eval_only:
                eval_values(cell)
            configs.append(cell_config(suite, cell))
            make_config(configs[-1].head, **configs[-1].policy)
        except (ValueError, KeyError, TypeError) as e:
            text = e.args[0] if isinstance(e, KeyError) and e.args else e
            raise ValueError(f"cell {cell.id}: {text}") from None
    return configs


def bf16_emulation_warning(suite: Suite, configs: list["TrainConfig"]) -> str | None:
    """What to tell a user about to run these cells under bf16 autocast on a CPU that emulates it; None when none
    would."""
    from bridgepolicy.bf16 import bf16_emulated

    if not any(bf16_emulated(c.precision, c.device) for c in configs):
        return None
    return (f"bench {suite.name}: its cells train under bf16 autocast, and this CPU ({cpu_model()}) has no bfloat16 "
            "units: their products run as float32 kernels on bf16 inputs, at about float32's speed "
            "(docs/performance.md); a machine whose CPU has AVX512-BF16 or AMX runs them faster")


def default_jobs(threads: list[int]) -> int:
    """How many cells run at once by default: as many as the cores hold at the cells' ``threads`` (one at a
    time for cells that take every core, as cpu8's do)."""
    fewest = min(threads, default=0)
    return max(1, (os.cpu_count() or 1) // fewest) if fewest else 1


def run_suite(
    suite: Suite, results_dir: Path, data_dir: Path, work_dir: Path, shard_spec: str | None = None,
    sweep: dict[str, list[Any]] | None = None, limit: int | None = None, minutes: float | None = None,
    cell_ids: list[str] | None = None, jobs: int | None = None,
) -> list[dict[str, Any]]:
    """Run the suite's missing cells (this shard's share), ``jobs`` at a time (default ``default_jobs``);
    returns the records made now.

    ``minutes`` bounds the run for a machine lent for a while: a cell starts only if, at the median time of
    the suite's cells of its method done so far (``expected_cell_seconds``), it would end within that many
    minutes of the start (before any cell is done, a cell starts while time is left), and a cell that started
    stops, its checkpoint written, as soon as its own pace says it would not (``train``'s ``finish_by``: a
    method with no cell done yet, or a machine slower than the ones before). Stopping between cells loses
    nothing; a cell stopped so resumes from its checkpoint on this machine."""
    chosen = shard(only(cells(suite, sweep), cell_ids), shard_spec)
    todo = [c for c in chosen if not result_path(results_dir, c).exists()]
    todo = todo[:limit] if limit else todo
    configs = check_configs(suite, todo)
    threads = [c.threads for c in configs]
    if warning := bf16_emulation_warning(suite, configs):
        print(warning, flush=True)
    jobs = min(jobs or default_jobs(threads), max(len(todo), 1))
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    _git_commit()  # before the first cell: a commit made while the suite runs is not the code running
    deadline = None if minutes is None else time.time() + minutes * 60
    # An evaluation-only cell runs right after its source, in the same worker, while the trained policy is on
    # disk (a new machine has lost the policies of the runs before it); a source whose policy is gone and that is
    # not to be trained anyway is trained again, once for all its evaluations. Evaluations whose source's policy
    # is here run last.
    evals = [c for c in todo if c.eval_only]
    trains = [c for c in todo if not c.eval_only]
    trains += list(dict.fromkeys(c.source for c in evals if needs_training(c, work_dir) and c.source not in trains))
    groups = [[t, *(c for c in evals if c.source == t)] for t in trains]
    groups += [[c] for c in evals if c.source not in trains]
    order = [c for g in groups for c in g]
    number = {c: k for k, c in enumerate(order, 1)}
    groups = [[(number[c], c) for c in g] for g in groups]
    if jobs == 1:
        return _run_cells(suite, [kc for g in groups for kc in g], len(order), results_dir, data_dir, work_dir,
                          deadline, minutes)
    for c in order:  # here, not by two workers at once (a dataset already there is only looked up)
        cell_dataset(suite, c, data_dir)
    most = max(threads)
    busy = f" ({jobs} x {most} threads on {os.cpu_count()} cores: more threads than cores)" \
        if most and jobs * most > (os.cpu_count() or 1) else ""
    print(f"bench {suite.name}: {len(order)} cells, {jobs} at a time{busy}", flush=True)
    done, failures = [], []
    job = functools.partial(_one_cell, suite, len(order), results_dir, data_dir, work_dir, deadline, minutes, jobs)
    # each worker takes the next cell when it is free, so a slow cell does not hold the others up
    with worker_pool(jobs) as pool:
        for recs, error in pool.imap_unordered(job, groups, chunksize=1):
            done += recs
            failures += [error] if error else []
    if failures:
        raise RuntimeError(f"bench {suite.name}: {len(failures)} cell(s) failed; the others are saved and a rerun "
                           "does the rest:\n" + "\n".join(failures))
    return done


def worker_pool(jobs: int) -> "multiprocessing.pool.Pool":
    """The pool that runs cells side by side: a fresh interpreter per cell (torch's thread pool is not fork-safe),
    each of which ends itself when the bench process that started it has died (``_end_with_parent``)."""
    return multiprocessing.get_context("spawn").Pool(jobs, maxtasksperchild=1, initializer=_end_with_parent,
                                                     initargs=(os.getpid(),))


def _end_with_parent(parent: int) -> None:
    """A worker's start: a thread that ends the worker once the bench process that started it has died, however
    that died (``kill``, a ``timeout``: the worker is then some other process's child), so that no worker goes on
    training into the run folders that a rerun trains into too; its checkpoints are written whole or not at all.
    (Linux's parent-death signal is tied to the thread that started a worker, and the pool starts workers from
    threads of its own: with it, a pool's shutdown hung.)"""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="end-with-parent", daemon=True).start()


def _one_cell(suite: Suite, total: int, results_dir: Path, data_dir: Path, work_dir: Path, deadline: float | None,
              minutes: float | None, at_once: int, group: list[tuple[int, Cell]]) -> tuple[list[dict], str | None]:
    """A parallel worker's share: a cell and the evaluation-only cells of its policy, numbered; their records
    (fewer if the time ran out first) and the error that stopped them, if any."""
    done: list[dict] = []
    try:
        _run_cells(suite, group, total, results_dir, data_dir, work_dir, deadline, minutes, at_once, done)
        return done, None
    except Exception:
        import traceback

        return done, f"{group[len(done)][1].id}:\n{traceback.format_exc()}"


def _run_cells(suite: Suite, numbered: list[tuple[int, Cell]], total: int, results_dir: Path, data_dir: Path,
               work_dir: Path, deadline: float | None, minutes: float | None, at_once: int = 1,
               done: list[dict] | None = None) -> list[dict]:
    """Run cells (numbered k of ``total``) one after the other until the deadline would be passed; their
    records are appended to ``done`` as they finish (returned)."""
    from bridgepolicy.train import WouldOverrun

    finished, done = load_results(results_dir), [] if done is None else done
    machine = this_cpu() if deadline is not None else {}
    for i, (k, cell) in enumerate(numbered):
        if deadline is not None:
            left = deadline - time.time()
            need = expected_cell_seconds(finished, cell.method, machine, cell_data(suite, cell)[1],
                                         cell.eval_only) or 0.0
            if need >= left:
                n = len(numbered) - i
                what = f"stopping with {n} cell{'s' * (n != 1)} to do" if at_once == 1 else f"skipping cell {k}/{total}"
                print(f"bench {suite.name}: {what}: the next would take about {need / 60:.1f} min and "
                      f"{max(left, 0) / 60:.1f} of the {minutes:g} min are left", flush=True)
                break
        again = result_path(results_dir, cell).exists()  # a source trained again for its policy only
        print(f"bench {suite.name}: cell {k}/{total} {cell.id}" + (" (trained again for its policy; its result "
                                                                  "file stays)" if again else ""), flush=True)
        try:
            rec = run_cell(suite, cell, results_dir, data_dir, work_dir, at_once, write=not again, finish_by=deadline)
        except WouldOverrun as e:
            print(f"bench {suite.name}: cell {k}/{total} {cell.id} {e}; its checkpoint stays (a rerun resumes it)"
                  + (f", and {len(numbered) - i - 1} more not started" if len(numbered) - i - 1 else ""), flush=True)
            break
        best = rec["best5_success_rate"]
        print(f"  {'' if at_once == 1 else f'cell {k}: '}final {rec['final_success_rate']:.2f}  "
              + (f"best5 {best:.2f}  " if best is not None else "") + f"{rec['cell_seconds']:.0f} s", flush=True)
        done.append(rec)
        finished.append(rec)
    return done


def suite_status(
    suite: Suite, results_dir: Path, work_dir: Path, shard_spec: str | None = None,
    sweep: dict[str, list[Any]] | None = None, cell_ids: list[str] | None = None,
) -> list[dict[str, Any]]:
    """Where each cell of the suite (this shard's share) stands: "done" with its result, "started" with the
    step of its newest checkpoint (a rerun resumes there), or "todo"."""
    from bridgepolicy.train import latest_checkpoint

    rows = []
    for cell in shard(only(cells(suite, sweep), cell_ids), shard_spec):
        result = result_path(results_dir, cell)
        row: dict[str, Any] = {"cell": cell.id, "state": "todo", "eval_only": cell.eval_only, "spec": cell}
        if result.exists():
            rec = json.loads(result.read_text())
            row.update(state="done", final=rec["final_success_rate"], best5=rec["best5_success_rate"],
                       seconds=rec["cell_seconds"], record=rec)
        elif (ckpt := latest_checkpoint(work_dir / cell.id)) is not None:
            row.update(state="started", step=int(ckpt.name.removeprefix("step_")))
        if cell.eval_only and row["state"] != "done":
            row["source_gone"] = needs_training(cell, work_dir)  # its source trains (again) first
        rows.append(row)
    return rows


def ran_in_one_go(record: dict[str, Any]) -> bool:
    """Whether a cell ran all its steps in one run, so that its ``cell_seconds`` is the whole cell's cost."""
    return record.get("steps_this_run") == record["config"]["steps"]


@dataclass
class CellCosts:
    """What finished cells cost. Medians count only the cells that ran all their steps in one go (a resumed
    cell's seconds are only those of the run that finished it); the total counts every cell so."""

    cells: int
    whole_cells: int  # cells that ran in one go
    median_cell_seconds: float | None
    median_step_seconds: dict[str, float]  # per method
    median_final_eval_seconds: float | None
    total_seconds: float
    cpus: list[str]
    cells_at_once: int = 1  # the most the finished cells ran at once
    precisions: list[str] = field(default_factory=lambda: ["fp32"])
    cpu_models: dict[str, int] = field(default_factory=dict)  # cells per CPU ("" for files that do not name one)

    @classmethod
    def of(cls, records: list[dict[str, Any]]) -> "CellCosts":
        whole = [r for r in records if ran_in_one_go(r)]
        per_method: dict[str, list[float]] = {}
        for r in whole:
            per_method.setdefault(r["method"], []).append(r["seconds_per_step"])
        evals = [r["final_eval_seconds"] for r in whole if r.get("final_eval_seconds")]
        return cls(
            cells=len(records), whole_cells=len(whole),
            median_cell_seconds=statistics.median(r["cell_seconds"] for r in whole) if whole else None,
            median_step_seconds={m: statistics.median(v) for m, v in per_method.items()},
            median_final_eval_seconds=statistics.median(evals) if evals else None,
            total_seconds=sum(r.get("cell_seconds", 0.0) for r in records),
            cpus=sorted({str(r.get("machine", {}).get("cpus")) for r in records}),
            cells_at_once=max((r.get("machine", {}).get("cells_at_once", 1) for r in whole), default=1),
            precisions=sorted({r["config"].get("precision", "fp32") for r in records if "config" in r}) or ["fp32"],
            cpu_models=dict(collections.Counter(cpu_label(r.get("machine", {})) for r in records).most_common()),
        )


def expected_cell_seconds(records: list[dict[str, Any]], method: str, machine: dict[str, Any],
                          n_points: int | None = None, eval_only: bool = False) -> float | None:
    """What a cell of ``method`` should take on ``machine`` (a ``this_cpu()``), from the finished cells that ran
    in one go: the median of that method's on the same CPU (its ``cpu_id`` too, where both files name one: two
    machines can share a model name and differ in speed), else on this kind of CPU (``cpu_label``), else on any;
    then likewise of every method's; None before any. Within each, the cells of clouds of ``n_points`` come
    first where some are done (a 512-point cell costs 1.6 to 1.7 times a 256-point one). A suite's methods can
    differ several times over in cost (DP's image encoder), and so can two machines.

    An evaluation-only cell (``eval_only``) costs one evaluation, minutes where a training cell costs tens of
    them: it is priced likewise from the finished evaluation-only cells, else from the final evaluations of the
    cells that trained (its source is trained before it, and priced as a training cell)."""
    whole = [r for r in records if ran_in_one_go(r)]
    if eval_only:
        found = _nearest_median([r for r in records if r.get("evaluates")], method, machine, n_points)
        if found is not None:
            return found
        whole = [{**r, "cell_seconds": r["final_eval_seconds"]} for r in whole if r.get("final_eval_seconds")]
    return _nearest_median(whole, method, machine, n_points)


def _nearest_median(records: list[dict[str, Any]], method: str, machine: dict[str, Any],
                    n_points: int | None) -> float | None:
    """The median ``cell_seconds`` of the records nearest to the cell: ``expected_cell_seconds``'s order."""
    label, cpu_id = cpu_label(machine), machine.get("cpu_id")
    same_kind = [r for r in records if cpu_label(r.get("machine", {})) == label]
    same_cpu = [r for r in same_kind if cpu_id and r["machine"].get("cpu_id") == cpu_id]
    pools = [same_cpu, same_kind, records]
    for pool in [[r for r in p if r["method"] == method] for p in pools] + pools:
        sized = [r for r in pool if n_points is not None and r.get("dataset", {}).get("n_points") == n_points]
        if pool:  # sized is a part of it
            return statistics.median(r["cell_seconds"] for r in sized or pool)
    return None


def cpu_label(machine: dict[str, Any]) -> str:
    """A result file's CPU in words ("AMD EPYC (AVX2, no bf16 units)"); "" where the file does not name it."""
    if "cpu" not in machine:
        return ""
    units = "bf16 units" if machine.get("bf16_units") else "no bf16 units"
    return f"{machine['cpu']} ({machine.get('cpu_capability', '?')}, {units})"


def load_results(results_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted(Path(results_dir).glob("*.json"))]


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("bridgepolicy", "torch", "metaworld", "mujoco", "diffusers", "numpy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


@functools.cache
def _git_commit() -> str | None:
    """HEAD when first asked (run_suite asks before its first cell): the commit of the code that runs."""
    try:
        root = Path(__file__).resolve().parents[2]
        return subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None
