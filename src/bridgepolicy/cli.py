"""The ``bridgepolicy`` command line. Each subcommand is a thin wrapper over the Python API."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Callable

Handler = Callable[[argparse.Namespace], int]
# name -> (help, the function that adds its arguments, the handler); filled by @command in reading order
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Handler]] = {}


def command(name: str, help_text: str, arguments: Callable[[argparse.ArgumentParser], None]):
    """Register a subcommand: its handler, with the function that declares its arguments beside it."""
    def register(handler: Handler) -> Handler:
        COMMANDS[name] = (help_text, arguments, handler)
        return handler

    return register


def _smoke_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--head", default="bridge", help="a policy head (`bridgepolicy info` lists them) or all")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/smoke")


@command("smoke", "train a head briefly on synthetic two-mode data and check it", _smoke_arguments)
def _smoke(args: argparse.Namespace) -> int:
    from bridgepolicy.policies import POLICIES
    from bridgepolicy.smoke import run_smoke

    heads = list(POLICIES) if args.head == "all" else [args.head]
    if unknown := [h for h in heads if h not in POLICIES]:
        raise ValueError(f"unknown policy head {unknown[0]!r}; expected one of {sorted(POLICIES)} or 'all'")
    for head in heads:
        print(f"smoke: training {head!r} on the synthetic two-mode problem for {args.steps} steps ...", flush=True)
        result = run_smoke(head, args.steps, args.out, args.seed)
        print(json.dumps(result))
        if not result["reload_identical"]:
            print(f"smoke: the reloaded {head!r} checkpoint predicts different actions", file=sys.stderr)
            return 1
    return 0


def _info_arguments(p: argparse.ArgumentParser) -> None:
    """No arguments."""


@command("info", "print the parameter count of every head and U-Net preset", _info_arguments)
def _info(args: argparse.Namespace) -> int:
    from bridgepolicy.networks.unet import UNET_PRESETS
    from bridgepolicy.policies import POLICIES, make_policy

    print("parameters (state_dim 9, action_dim 4, horizon 8, n_obs_steps 2, 512 points)")
    print(f"{'head':<20}{'unet':<8}{'total':>14}{'unet':>14}{'encoder':>12}{'aligner':>10}")
    for preset in UNET_PRESETS:
        for head in POLICIES:
            p = make_policy(head, unet=preset)
            aligner = p.num_parameters(p.aligner) if hasattr(p, "aligner") else 0
            unet = p.num_parameters(p.unet) if p.unet is not None else 0
            print(
                f"{head:<20}{preset:<8}{p.num_parameters():>14,}{unet:>14,}"
                f"{p.num_parameters(p.encoder):>12,}{aligner:>10,}"
            )
    return 0


def _tasks_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--simulator", help="only this simulator's tasks (metaworld, adroit)")


@command("tasks", "list the simulated tasks, by simulator and group", _tasks_arguments)
def _tasks(args: argparse.Namespace) -> int:
    from bridgepolicy.envs import registry

    sims = [s for s in registry.SIMULATORS if args.simulator in (None, s.name)]
    if not sims:
        raise SystemExit(f"tasks: unknown simulator {args.simulator!r}; "
                         f"known: {', '.join(s.name for s in registry.SIMULATORS)}")
    for sim in sims:
        print(f"{sim.name}: {sim.about}")
        groups: dict[str, list[str]] = {}
        for task in sim.tasks:
            groups.setdefault(registry.task_group(task), []).append(task)
        for group, tasks in groups.items():
            print(f"  {group} ({len(tasks)}): {', '.join(tasks)}")
    return 0


def _collect_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, help="e.g. drawer-open (MetaWorld; v3 and paper names are accepted) or "
                                                 "adroit-door; `bridgepolicy tasks` lists them")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", required=True, help="path of the zarr dataset to write")
    p.add_argument("--seed", type=int, default=0, help="first episode seed; later episodes use the next seeds")
    p.add_argument("--max-attempts", type=int, default=None, help="give up after this many tries (10 x episodes)")
    p.add_argument("--n-points", type=int, default=512)
    p.add_argument("--camera", help="the scene camera to render (default: the simulator's, corner2 or fixed)")
    p.add_argument("--save-image", action="store_true",
                   help="also store the RGB frames (data/img), which the dp head reads")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"),
                   help="the stored RGB frames' size, resized from the render (Diffusion Policy's: 84 84; default: "
                        "the render's, 128 x 128 for MetaWorld)")
    p.add_argument("--save-depth", action="store_true", help="also store the depth frames (data/depth)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="environment config overrides, e.g. --set arm_in_state=true (Adroit)")
    p.add_argument("--overwrite", action="store_true")


@command("collect", "record successful expert demonstrations of a simulated task", _collect_arguments)
def _collect(args: argparse.Namespace) -> int:
    from bridgepolicy.configs import parse_assignments
    from bridgepolicy.data.collect import CollectConfig, collect
    from bridgepolicy.envs import registry

    if args.image_size and not args.save_image:
        raise ValueError("--image-size sets the size of the stored RGB frames: add --save-image to store them")
    fields = {**parse_assignments(args.set), "n_points": args.n_points,
              **({"camera": args.camera} if args.camera else {}),
              **({"rgb_size": tuple(args.image_size)} if args.image_size else {})}
    env = registry.config_from_dict({"task": args.task, **fields})
    config = CollectConfig(
        episodes=args.episodes, seed=args.seed, max_attempts=args.max_attempts,
        save_image=args.save_image, save_depth=args.save_depth, env=env,
    )
    _, report = collect(config, out=args.out, overwrite=args.overwrite)
    print(f"{env.task}: {report.summary()}")
    print(f"wrote {args.out}")
    return 0


def _show_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", nargs="?", help="a dataset written by collect")
    p.add_argument("--task", help="render a live episode of this task's expert instead")
    p.add_argument("--frames", type=int, default=3)
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="outputs/show.png")
    p.add_argument("--gif", help="with --task: also write the expert's whole episode as a GIF here")


@command("show", "picture a dataset or a live task: camera image beside the point cloud", _show_arguments)
def _show(args: argparse.Namespace) -> int:
    from bridgepolicy import viz

    if (args.path is None) == (args.task is None):
        raise SystemExit("show: give a dataset PATH or --task NAME (one of them)")
    if args.gif and not args.task:
        raise SystemExit("show: --gif records a live episode: it needs --task")
    if args.task:
        frames = viz.env_frames(args.task, args.frames, args.seed, gif=args.gif)
        if args.gif:
            print(f"wrote {args.gif}")
        title = f"{frames[0].title.split(' step')[0]}: camera and point cloud (seed {args.seed})"
    else:
        frames = viz.dataset_frames(args.path, args.frames, args.episode)
        title = f"{args.path}"
    out = viz.draw(frames, args.out, title)
    print(f"wrote {out}")
    return 0


def _train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", required=True)
    p.add_argument("--head", help="the policy head (default bridge; `bridgepolicy info` lists them)")
    p.add_argument("--preset", default="cpu", help="cpu (default) or paper")
    p.add_argument("--steps", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--out")
    p.add_argument("--resume", action="store_true", help="continue from the run folder's latest checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace the run that --out holds (default: refuse)")
    p.add_argument("--no-eval", action="store_true", help="skip the final evaluation in the simulator")
    p.add_argument("--minutes", type=float, help="stop, with a checkpoint and exit status 3, as soon as the run's "
                   "own pace says it would end later than this many minutes from now (continue with --resume)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config value, e.g. --set lr=3e-4 --set policy.unet=simple --set eval.episodes=5")


@command("train", "train a policy head on a demonstration dataset", _train_arguments)
def _train(args: argparse.Namespace) -> int:
    import time

    from bridgepolicy.configs import parse_assignments
    from bridgepolicy.train import WouldOverrun, preset, train

    overrides = parse_assignments(args.set)
    for key in ("dataset", "head", "steps", "out", "seed"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    if args.no_eval:
        overrides.setdefault("eval", {})["final"] = False
    if args.resume and args.overwrite:
        raise ValueError("--resume continues the run in --out and --overwrite replaces it: pass one of them")
    config = preset(args.preset, **overrides)
    if args.minutes is not None and not args.minutes > 0:
        raise ValueError(f"--minutes must be a positive number of minutes, got {args.minutes:g}")
    finish_by = None if args.minutes is None else time.time() + 60 * args.minutes
    try:
        result = train(config, resume=args.resume, overwrite=args.overwrite, finish_by=finish_by)
    except WouldOverrun as e:
        print(f"train: {e} (--minutes {args.minutes:g}); its checkpoint is written: continue with --resume --out "
              f"{config.out}", flush=True)
        return 3
    print(json.dumps(result.summary))
    return 0


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="a run folder, a checkpoint folder or a policy folder")
    p.add_argument("--task", help="default: the task of the run's dataset (or of --dataset)")
    p.add_argument("--dataset", help="evaluate in the environment this dataset was collected in "
                                     "(default: the dataset the run was trained on)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--envs", type=int, default=10, help="environments stepped in lockstep")
    p.add_argument("--seed", type=int, default=100_000)
    p.add_argument("--gifs", type=int, default=0)
    p.add_argument("--out", default="outputs/eval")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="environment config overrides")


@command("eval", "roll out a trained policy in its simulator and report its success rate", _eval_arguments)
def _eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bridgepolicy.configs import parse_assignments
    from bridgepolicy.data.dataset import load_dataset
    from bridgepolicy.envs import registry
    from bridgepolicy.evaluate import env_config_for, evaluate
    from bridgepolicy.train import load_trained

    policy = load_trained(args.checkpoint)
    env = parse_assignments(args.set)
    if args.task:
        env["task"] = args.task
    dataset = args.dataset
    for cfg_file in (Path(args.checkpoint) / "train_config.json", Path(args.checkpoint) / "policy" / "train_config.json"):
        if dataset is None and cfg_file.is_file():
            dataset = json.loads(cfg_file.read_text()).get("dataset") or None  # the run's own data
    if dataset:
        env_cfg = env_config_for(load_dataset(dataset, keys=["action"]).attrs, env)
    else:
        if "task" not in env:
            raise SystemExit("eval: the run does not name its dataset: give --task or --dataset")
        env_cfg = registry.config_from_dict({"n_points": policy.config.n_points, **env})
    result = evaluate(policy, env_cfg, args.episodes, args.envs, args.seed, gifs=args.gifs, out=args.out)
    lo, hi = result["ci95"]
    print(f"{env_cfg.task}: success {result['success_rate']:.2f} (95% CI {lo:.2f}-{hi:.2f}) over {result['episodes']} "
          f"episodes; results in {args.out}/eval.json")
    return 0


def _run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task")
    p.add_argument("--head")
    p.add_argument("--episodes", type=int)
    p.add_argument("--preset")
    p.add_argument("--seed", type=int)
    p.add_argument("--out", default="outputs/run")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="training config overrides")


@command("run", "the main job: collect demos, train BridgePolicy, evaluate, write a report", _run_arguments)
def _run(args: argparse.Namespace) -> int:
    from bridgepolicy.configs import from_dict, parse_assignments
    from bridgepolicy.pipeline import RunConfig, run

    cfg = {k: v for k, v in vars(args).items() if k in ("task", "head", "episodes", "out", "seed", "preset") and v is not None}
    sets = parse_assignments(args.set)
    if sets:
        cfg["train"] = sets
    summary = run(from_dict(RunConfig, cfg))
    print(f"run: {summary['head']} on {summary['task']}: success {summary['final_success_rate']:.2f} "
          f"(95% CI {summary['final_success_ci95'][0]:.2f}-{summary['final_success_ci95'][1]:.2f}) in "
          f"{summary['total_seconds']:.0f} s; report in {args.out}/report.md")
    return 0


def _suite_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", default="cpu8", help="a suite of bridgepolicy.bench.SUITES (default: cpu8)")
    p.add_argument("--root", default="benchmarks", help="results/SUITE, data/ and runs/SUITE live here")


def _bench_arguments(p: argparse.ArgumentParser) -> None:
    _suite_arguments(p)
    p.add_argument("--shard", help="I/N: take the cells whose index modulo N is I")
    p.add_argument("--cell", action="append", metavar="ID", help="only this cell (repeatable), e.g. "
                   "door-open__BridgePolicy__seed0; --list names them")
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2", help="cross the cells with config values")
    p.add_argument("--limit", type=int, help="run at most this many cells now")
    p.add_argument("--minutes", type=float, help="start no cell that would end (at the median time so far of its "
                   "method's cells, this CPU's where there are some) more than this many minutes from now, and "
                   "stop one whose own pace says it would (its checkpoint kept: a rerun here resumes it)")
    p.add_argument("--jobs", type=int, help="cells run at once, each in a process of its own (default: the cores "
                   "over the cells' threads: one at a time for cpu8, two on two cores for the fast path's suites)")
    p.add_argument("--list", action="store_true", help="print where each cell stands (done, started, todo); run nothing")


@command("bench", "run the missing cells of a benchmark suite (resumable, shardable)", _bench_arguments)
def _bench(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bridgepolicy.bench import get_suite, run_suite, suite_status
    from bridgepolicy.configs import parse_sweep

    suite = get_suite(args.suite)
    sweep = parse_sweep(args.sweep)
    root = Path(args.root)
    results, runs = root / "results" / suite.results_folder, root / "runs" / suite.results_folder
    if args.list:
        return _bench_list(suite, suite_status(suite, results, runs, args.shard, sweep, args.cell))
    run_suite(suite, results, root / "data", runs, args.shard, sweep, args.limit, args.minutes, args.cell, args.jobs)
    return 0


def _bench_list(suite, rows: list[dict]) -> int:
    from bridgepolicy.bench import (CellCosts, bf16_emulation_warning, cell_config, cell_data, expected_cell_seconds,
                                    this_cpu)

    for r in rows:
        detail = ""
        if r["state"] == "done":
            # an evaluation-only cell has one evaluation, so no best-5; it names the policy it evaluated
            how = f"evaluates {r['record']['evaluates']}" if r["eval_only"] else f"best5 {r['best5']:.2f}"
            detail = f"final {r['final']:.2f}  {how}  {r['seconds']:.0f} s"
        elif r["state"] == "started":
            detail = f"newest checkpoint at step {r['step']}"
        print(f"{r['state']:8s} {r['cell']:45s} {detail}".rstrip())
    done = [r["record"] for r in rows if r["state"] == "done"]
    to_do = [r["spec"] for r in rows if r["state"] != "done" and not r["eval_only"]]
    # the sources that evaluations left to do train again first: their policies are not on this machine
    again = list(dict.fromkeys(r["spec"].source for r in rows if r.get("source_gone")))
    again = [c for c in again if c not in to_do]
    to_do += again
    left = len(to_do)
    evals_left = sum(r["state"] != "done" and r["eval_only"] for r in rows)
    eta = ""
    machine = this_cpu()
    seconds = [expected_cell_seconds(done, c.method, machine, cell_data(suite, c)[1]) for c in to_do]
    if to_do and None not in seconds:
        # as many at once as the cells done ran; a method with no cell done yet is counted at the median of all
        unseen = sorted({c.method for c in to_do} - {r["method"] for r in done})
        hours = sum(seconds) / CellCosts.of(done).cells_at_once / 3600
        eta = (f"; at the median time so far of each method's cells (this CPU's where it has some), about "
               f"{hours:.1f} h to go for the {left} cell{'s' * (left != 1)} to train"
               + (f" ({len(again)} of them again, for the policies that evaluations read)" if again else "")
               + (f" ({', '.join(unseen)}: none done yet, counted at the median of all)" if unseen else ""))
    if evals_left:
        evals = [expected_cell_seconds(done, r["spec"].method, machine, cell_data(suite, r["spec"])[1], True)
                 for r in rows if r["state"] != "done" and r["eval_only"]]
        total = sum(evals) if None not in evals else None
        priced = "" if total is None else \
            f" (about {f'{total / 60:.0f} min' if total >= 90 else f'{total:.0f} s'} more at their median time)"
        eta += f", and {evals_left} evaluation-only cell{'s' * (evals_left != 1)}{priced}"
    print(f"suite {suite.name}: {len(done)} of {len(rows)} cells done{eta}")
    to_train = [cell_config(suite, c) for c in to_do]
    if warning := bf16_emulation_warning(suite, to_train):
        print(warning + "; the estimate above is at the speed of the machines that ran the cells done")
    return 0


def _bench_report_arguments(p: argparse.ArgumentParser) -> None:
    _suite_arguments(p)
    p.add_argument("--results", nargs="+", help="result folders to merge (default: ROOT/results/SUITE)")
    p.add_argument("--out", help="report to write (default: docs/results.md for cpu8, docs/results-NAME.md for "
                                 "another table, docs/learning-curve[-NAME].md for a curve suite, "
                                 "docs/ablations.md for an ablation suite)")


@command("bench-report", "write docs/results.md from a suite's result files", _bench_report_arguments)
def _bench_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bridgepolicy.bench import get_suite
    from bridgepolicy.bench_report import default_report_path, write_report

    suite = get_suite(args.suite)
    dirs = [Path(d) for d in args.results] if args.results else [Path(args.root) / "results" / suite.results_folder]
    out = write_report(suite, dirs, Path(args.out) if args.out else default_report_path(suite))
    print(f"wrote {out}")
    return 0


def _serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="a run folder, a checkpoint folder or a policy folder")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--warmup", type=int, default=3, help="inferences to run before accepting requests")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--max-message-mb", type=float, default=16.0, help="larger requests are answered with an error")
    p.add_argument("--max-batch", type=int, default=64)
    p.add_argument("--log-every", type=int, default=100, help="log latency percentiles every N requests")


@command("serve", "serve a trained policy over WebSocket (msgpack) to a robot's control loop", _serve_arguments)
def _serve(args: argparse.Namespace) -> int:
    import logging

    import torch

    from bridgepolicy.serving import PolicyServer, ServerConfig
    from bridgepolicy.train import load_trained, resolve_device

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    # the values are checked before the checkpoint is loaded
    config = ServerConfig(host=args.host, port=args.port, max_message_bytes=int(args.max_message_mb * 2**20),
                          max_batch=args.max_batch, warmup=args.warmup, log_every=args.log_every)
    if args.threads < 0:
        raise ValueError(f"--threads must be 0 (torch's default) or more, got {args.threads}")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    policy = load_trained(args.checkpoint).to(device)
    server = PolicyServer(policy, config)
    if args.warmup:
        times = server.warmup()
        print(f"warmup: {len(times)} inferences, " + ", ".join(f"{t:.0f}" for t in times) + " ms", flush=True)
    m = server.metadata
    try:
        server.serve_forever(on_ready=lambda port: print(
            f"serving {m['policy']} (state {m['state_dim']}, {m['n_obs_steps']} obs steps, {m['n_points']} points "
            f"-> {m['horizon']} x {m['action_dim']} actions) on ws://{args.host}:{port}", flush=True))
    except KeyboardInterrupt:  # a second Ctrl-C while an inference ran
        print("stopped in the middle of an inference", file=sys.stderr)
        return 130
    return 0


def _cloud_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("frame", help=".npy depth (H, W) or organised cloud (H, W, 3+), .npz (depth/points, rgb), "
                                  "or a 16-bit .png depth image")
    p.add_argument("--calibration", required=True, help="YAML or JSON file: intrinsics, cam_to_base, crop box")
    p.add_argument("--rgb", help="a colour image registered to the depth (.png or (H, W, 3) uint8 .npy)")
    p.add_argument("--n-points", type=int, help="override the calibration file's n_points")
    p.add_argument("--out", default="outputs/cloud.npy")
    p.add_argument("--picture", help="also draw the cloud (PNG) with the crop box")


@command("cloud", "turn a saved camera frame into the policy's point cloud (base frame)", _cloud_arguments)
def _cloud(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    import numpy as np

    from bridgepolicy import viz
    from bridgepolicy.camera import DepthCamera, load_calibration, read_frame, read_rgb

    overrides = {"n_points": args.n_points} if args.n_points else {}
    calib = load_calibration(args.calibration, **overrides)
    frame = read_frame(args.frame)
    colors = read_rgb(args.rgb) if args.rgb else frame.get("rgb")
    camera = DepthCamera(calib)
    t0 = time.perf_counter()
    cloud = camera.cloud(depth=frame.get("depth"), points=frame.get("points"), colors=colors)
    ms = (time.perf_counter() - t0) * 1e3
    base, _ = camera.base_points(depth=frame.get("depth"), points=frame.get("points"))
    shape = (frame.get("depth") if "depth" in frame else frame["points"]).shape
    print(f"{args.frame}: {shape[0]} x {shape[1]} frame, {len(base)} valid readings -> {len(cloud)} points "
          f"({cloud.shape[1]} channels) in the base frame, {ms:.0f} ms")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.save(out, cloud)
    print(f"wrote {out}")
    if args.picture:
        box = (np.asarray(calib.crop_low), np.asarray(calib.crop_high))
        png = viz.draw([viz.Frame(cloud, None, Path(args.frame).name, full_cloud=base, crop=box)], args.picture)
        print(f"wrote {png}")
    return 0


def _convert_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("format", choices=["dp3", "robomimic", "lerobot"])
    p.add_argument("source", help="the DP3 .zarr folder, the robomimic .hdf5 file or the LeRobot dataset folder")
    p.add_argument("--out", required=True, help="path of the zarr dataset to write")
    p.add_argument("--n-points", type=int, help="farthest-point sample every cloud to this many points")
    p.add_argument("--xyz-only", action="store_true", help="drop the clouds' colour channels")
    p.add_argument("--crop-low", type=float, nargs=3, metavar=("X", "Y", "Z"), help="crop box, in the cloud's frame")
    p.add_argument("--crop-high", type=float, nargs=3, metavar=("X", "Y", "Z"))
    p.add_argument("--state-keys", nargs="+", help="robomimic: obs keys concatenated into the state "
                                                    "(default robot0_eef_pos robot0_eef_quat robot0_gripper_qpos); "
                                                    "lerobot: the state column (default observation.state)")
    p.add_argument("--point-cloud-key", help="robomimic obs key / LeRobot column of the clouds")
    p.add_argument("--filter-key", help="robomimic: convert only the demos of mask/FILTER_KEY (e.g. train)")
    p.add_argument("--keep-images", action="store_true", help="dp3: also copy data/img and data/depth")
    p.add_argument("--overwrite", action="store_true")


@command("convert", "convert recorded demonstrations (DP3 zarr, robomimic HDF5, LeRobot) to a dataset", _convert_arguments)
def _convert(args: argparse.Namespace) -> int:
    from bridgepolicy.data.convert import CloudOptions, convert

    for flag, used, formats in (("--keep-images", args.keep_images, ("dp3",)),
                                ("--filter-key", args.filter_key, ("robomimic",)),
                                ("--state-keys", args.state_keys, ("robomimic", "lerobot")),
                                ("--point-cloud-key", args.point_cloud_key, ("robomimic", "lerobot"))):
        if used and args.format not in formats:
            raise ValueError(f"{flag} applies to {' and '.join(formats)} sources, not {args.format}")
    cloud = CloudOptions(n_points=args.n_points, xyz_only=args.xyz_only,
                         crop_low=tuple(args.crop_low) if args.crop_low else None,
                         crop_high=tuple(args.crop_high) if args.crop_high else None)
    options: dict = {}
    if args.format == "dp3":
        options["keep_images"] = args.keep_images
    elif args.format == "robomimic":
        options.update(point_cloud_key=args.point_cloud_key or "point_cloud", filter_key=args.filter_key)
        if args.state_keys:
            options["state_keys"] = args.state_keys
    else:
        options.update(point_cloud_key=args.point_cloud_key or "observation.point_cloud")
        if args.state_keys:
            if len(args.state_keys) != 1:
                raise ValueError("a LeRobot dataset's state is one column: give one --state-keys name")
            options["state_key"] = args.state_keys[0]
    report = convert(args.format, args.source, args.out, cloud, overwrite=args.overwrite, **options)
    print(report.summary())
    print(f"wrote {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bridgepolicy", description=__doc__)
    parser.add_argument("--debug", action="store_true",
                        help=f"show the traceback of an error (or set {DEBUG_VARIABLE}=1)")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (help_text, arguments, handler) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        arguments(p)
        p.set_defaults(func=handler)
    return parser


DEBUG_VARIABLE = "BRIDGEPOLICY_DEBUG"
# Errors the library raises for bad input, a missing file or a refused action carry their own explanation
USER_ERRORS = (ValueError, KeyError, TypeError, OSError, RuntimeError)


def main(argv: list[str] | None = None) -> int:
    """Run a command; an error ends in one line that names what is at fault and exit code 2 (``--debug`` or
    BRIDGEPOLICY_DEBUG=1 shows the traceback instead)."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except Exception as e:
        if args.debug or os.environ.get(DEBUG_VARIABLE, "") not in ("", "0"):
            raise
        text = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        if not isinstance(e, USER_ERRORS) or not text:
            text = f"{type(e).__name__}: {text} (bridgepolicy --debug {args.command} ... shows the traceback)"
        print(f"bridgepolicy {args.command}: error: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
