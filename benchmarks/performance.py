"""Speed figures for docs/performance.md: inference latency, the sampler's overhead over its floor,
training throughput by stage, environment steps and evaluation episodes per minute.

    .venv/bin/python benchmarks/performance.py [--presets cpu simple paper] [--out docs/performance.md]
    python benchmarks/performance.py --device cuda --presets paper --out docs/performance-gpu.md

On a GPU every clock read waits for the device's queue (torch.cuda.synchronize); the environment figures
are the CPU's and are left out there.

The floor of a sampler is the cost of the encoder (and, for the bridge, the aligner) plus NFE forward
passes of the U-Net at the same batch, measured in the same run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from bridgepolicy.bench import cpu_model
from bridgepolicy.policies import make_policy
from bridgepolicy.train import training_step

HEADS = ("bridge", "diffusion", "flow", "regression")
DEVICE = torch.device("cpu")  # set by --device


def _device_flag() -> str:
    return f" --device {DEVICE}" if DEVICE.type != "cpu" else ""


def clock() -> float:
    """perf_counter once the device has finished the work queued so far."""
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter()


def timed(fn, reps: int, warmup: int = 2) -> float:
    """Median seconds of fn() over reps calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(reps):
        t0 = clock()
        fn()
        out.append(clock() - t0)
    return float(np.median(out))


def timed_pair(fa, fb, reps: int, warmup: int = 2) -> tuple[float, float, float]:
    """Median seconds of fa() and of fb(), called alternately so that drift in the machine's speed hits
    both alike, and the median of the per-repetition ratio fa / fb."""
    t = timed_alternately({"a": fa, "b": fb}, reps, warmup)
    ta, tb = np.array(t["a"]), np.array(t["b"])
    return float(np.median(ta)), float(np.median(tb)), float(np.median(ta / tb))


def timed_alternately(fns: dict, reps: int, warmup: int = 2) -> dict[str, list[float]]:
    """Seconds of each fn() per repetition, the fns called in turn within every repetition so that drift in
    the machine's speed hits all alike."""
    for _ in range(warmup):
        for f in fns.values():
            f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            t0 = clock()
            f()
            times[k].append(clock() - t0)
    return times


def fake_obs(B: int, n_points: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = {
        "observation.state": torch.randn(B, 2, 9, generator=g),
        "observation.point_cloud": torch.randn(B, 2, n_points, 3, generator=g),
        "action": torch.randn(B, 8, 4, generator=g),
    }
    return {k: v.to(DEVICE) for k, v in obs.items()}


def policy_for(head: str, preset: str, n_points: int):
    torch.manual_seed(0)
    p = make_policy(head, unet=preset, n_points=n_points)
    p.fit_normalizer({k: v.cpu() for k, v in fake_obs(64, n_points, seed=1).items()})  # fitted where it was built
    return p.to(DEVICE).eval()


def nfe_of(p) -> int:
    """U-Net passes per chunk."""
    if p.name == "diffusion":
        return p.config.num_inference_steps
    return 1 if p.name == "regression" else p.config.nfe


@torch.inference_mode()
def inference_rows(presets: list[str], n_points: int) -> list[str]:
    """Total and floor are timed alternately in every repetition (this machine's speed drifts); the
    overhead is the median over repetitions of total / floor - 1."""
    rows = []
    for preset in presets:
        for B in (1, 20):
            reps = 7 if preset == "paper" else 40
            for head in HEADS:
                p = policy_for(head, preset, n_points)
                obs = fake_obs(B, n_points)
                gen = torch.Generator(device=DEVICE).manual_seed(0)
                prepared = p._prepare_obs(obs, stacked=True)
                cond = p.encoder(prepared["point_cloud"], prepared["state"])
                x = torch.randn(B, 8, 4, device=DEVICE)
                t = torch.zeros(B, dtype=torch.long, device=DEVICE)
                unet_in = torch.cat([x, x], -1) if getattr(p.config, "aT_as_input", False) else x
                nfe = nfe_of(p)
                parts = {
                    "total": lambda: p.predict_action_chunk(obs, gen),
                    "encoder": lambda: p.encoder(prepared["point_cloud"], prepared["state"]),
                    "aligner": (lambda: p.aligner(prepared["point_cloud"], prepared["state"])) if head == "bridge" else None,
                    "unet": lambda: [p.unet(unet_in, t, cond) for _ in range(nfe)],
                }
                times = {k: [] for k, f in parts.items() if f is not None}
                for rep in range(reps + 2):
                    for k in times:
                        t0 = clock()
                        parts[k]()
                        if rep >= 2:  # the first two are warm-up
                            times[k].append(clock() - t0)
                T = {k: np.array(v) for k, v in times.items()}
                floor = T["encoder"] + T.get("aligner", 0) + T["unet"]
                over = np.median(T["total"] / floor - 1)
                med = {k: float(np.median(v)) * 1e3 for k, v in T.items()}
                rows.append(
                    f"| {preset} | {B} | {head} | {nfe} | {med['total']:.1f} | {med['encoder']:.1f} | "
                    f"{med.get('aligner', 0.0):.1f} | {med['unet'] / nfe:.2f} | {float(np.median(floor)) * 1e3:.1f} | "
                    f"{100 * over:+.1f}% |"
                )
                print(rows[-1], flush=True)
    return rows


def train_step(p, opt, batch, bf16: bool = False) -> None:
    """One optimiser step, the one train.py takes (``bridgepolicy.train.training_step``)."""
    training_step(p, batch, opt, bf16=bf16)


def training_rows(presets: list[str], n_points: int, batch: int) -> list[str]:
    ds = synthetic_windows(n_points)
    rows = []
    for preset in presets:
        reps = 3 if preset == "paper" else 10
        for head in ("bridge", "diffusion"):
            p = policy_for(head, preset, n_points).train()
            opt = torch.optim.AdamW(p.parameters(), lr=1e-4)
            idx = np.arange(batch)
            data = timed(lambda: ds.batch(idx), reps)
            b = ds.batch(idx)
            full = timed(lambda: train_step(p, opt, b), reps)
            prepared = p._prepare_obs(b, stacked=True)

            def enc_fb():
                p.zero_grad(set_to_none=True)
                p.encoder(prepared["point_cloud"], prepared["state"]).sum().backward()

            enc = timed(enc_fb, reps)
            cond = p.encoder(prepared["point_cloud"], prepared["state"]).detach()
            x = torch.randn(batch, 8, 4, device=DEVICE)
            t = torch.randint(0, 100, (batch,), device=DEVICE)

            def unet_fb():
                p.zero_grad(set_to_none=True)
                p.unet(x, t, cond).sum().backward()

            unet = timed(unet_fb, reps)
            loss, _ = p(b)
            loss.backward()
            optim = timed(opt.step, reps)
            rest = full - enc - unet - optim
            rows.append(
                f"| {preset} | {head} | {batch} | {batch / (full + data):.0f} | {data * 1e3:.1f} ({100 * data / (full + data):.1f}%) "
                f"| {enc * 1e3:.0f} | {unet * 1e3:.0f} | {optim * 1e3:.0f} | {rest * 1e3:.0f} | {(full + data) * 1e3:.0f} |"
            )
            print(rows[-1], flush=True)
    return rows


def synthetic_windows(n_points: int):
    from bridgepolicy.data.dataset import Demonstrations, WindowDataset

    rng = np.random.default_rng(0)
    T = 1000
    demos = Demonstrations(
        {"point_cloud": rng.normal(size=(T, n_points, 3)).astype(np.float32),
         "state": rng.normal(size=(T, 9)).astype(np.float32), "action": rng.normal(size=(T, 4)).astype(np.float32)},
        np.array([250, 500, 750, 1000]), {},
    )
    return WindowDataset(demos)


def bf16_section(presets: list[str], n_points: int, batch: int) -> str:
    """The point encoder alone, then a whole training step (forward + backward + AdamW, as train.py runs it:
    forward and loss under autocast, float32 weights) in float32, bf16 and bf16-encoders."""
    from bridgepolicy.networks.encoders import ObservationEncoder

    torch.manual_seed(0)
    enc = ObservationEncoder(9, 3, 2).to(DEVICE)
    pc = torch.rand(batch, 2, n_points, 3, device=DEVICE) * 2 - 1
    st = torch.rand(batch, 2, 9, device=DEVICE) * 2 - 1

    def fb(bf16: bool):
        enc.zero_grad(set_to_none=True)
        with torch.autocast(DEVICE.type, dtype=torch.bfloat16, enabled=bf16):
            out = enc(pc, st)
        out.float().sum().backward()

    f32, bf16, ratio = timed_pair(lambda: fb(False), lambda: fb(True), 10)
    lines = [f"Point encoder forward + backward, batch {batch} x 2 clouds x {n_points} points: float32 "
             f"{f32 * 1e3:.0f} ms, bfloat16 autocast {bf16 * 1e3:.0f} ms ({ratio:.2f}x).", "",
             "Each pair is timed alternately in one loop; the speed-up is the median of the per-repetition "
             f"ratios. This section alone: `.venv/bin/python benchmarks/performance.py --bf16-only{_device_flag()} --presets "
             f"{' '.join(presets)} --points {n_points}`.", "",
             f"A whole training step at batch {batch}, the three precisions timed alternately (`--set precision=...`; "
             "bf16-encoders keeps the U-Net in float32):", "",
             "| U-Net | head | fp32 step ms | bf16 step ms | bf16-encoders step ms | bf16 speed-up | bf16-encoders speed-up |",
             "|---|---|---|---|---|---|---|"]
    b = synthetic_windows(n_points).batch(np.arange(batch))
    for preset in presets:
        reps = 3 if preset == "paper" else 10
        for head in ("bridge", "diffusion", "flow"):
            p = policy_for(head, preset, n_points).train()
            opt = torch.optim.AdamW(p.parameters(), lr=1e-4)

            def step(precision: str) -> None:
                p.unet.autocast = precision != "bf16-encoders"  # what train() sets for the precision
                train_step(p, opt, b, bf16=precision != "fp32")

            t = timed_alternately({m: (lambda m=m: step(m)) for m in ("fp32", "bf16", "bf16-encoders")}, reps)
            med = {m: float(np.median(v)) * 1e3 for m, v in t.items()}
            up = {m: float(np.median(np.array(t["fp32"]) / np.array(t[m]))) for m in ("bf16", "bf16-encoders")}
            lines.append(f"| {preset} | {head} | {med['fp32']:.0f} | {med['bf16']:.0f} | {med['bf16-encoders']:.0f} | "
                         f"{up['bf16']:.2f}x | {up['bf16-encoders']:.2f}x |")
            print(lines[-1], flush=True)
    return "\n".join(lines)


def env_rows(episodes: int) -> list[str]:
    from bridgepolicy.envs.metaworld import MetaWorldConfig, make_env
    from bridgepolicy.evaluate import evaluate

    env = make_env("door-open", n_points=256)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (200, 4))
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    steps_per_s = len(actions) / (time.perf_counter() - t0)
    env.close()
    p = policy_for("bridge", "cpu", 256)
    cfg = MetaWorldConfig(task="door-open", n_points=256, max_episode_steps=100)
    rows = [f"| door-open, 256 points, random actions | env steps/s | {steps_per_s:.0f} |"]
    for n_envs in (1, episodes):
        r = evaluate(p, cfg, episodes=episodes, n_envs=n_envs, progress=False)
        rows.append(f"| {episodes} episodes of 100 steps, untrained bridge (cpu), n_envs={n_envs} | episodes/min | "
                    f"{60 * episodes / r['seconds']:.1f} |")
        print(rows[-1], flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--presets", nargs="+", default=["cpu", "simple", "paper"])
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--out", default="docs/performance.md")
    ap.add_argument("--device", default="cpu", help="cpu, or cuda (then the environment figures are left out)")
    ap.add_argument("--inference-only", action="store_true", help="print only the inference table's rows")
    ap.add_argument("--bf16-only", action="store_true",
                    help="measure only the bfloat16 comparison and rewrite that section of --out in place")
    args = ap.parse_args()
    global DEVICE
    DEVICE = torch.device(args.device)
    if DEVICE.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"--device {args.device}: torch {torch.__version__} sees no CUDA device")
    torch.set_num_threads(2)
    if args.bf16_only:
        out = Path(args.out)
        text, head, tail = out.read_text(), "## Lower precision\n", "\n## Reading the figures"
        start, end = text.index(head) + len(head), text.index(tail)
        out.write_text(text[:start] + "\n" + bf16_section(args.presets, args.points, args.batch) + "\n" + text[end:])
        print(f"rewrote the lower-precision section of {args.out}")
        return
    if args.inference_only:
        inference_rows(args.presets, args.points)
        return
    cpu = cpu_model()
    gpu = torch.cuda.get_device_name(DEVICE) if DEVICE.type == "cuda" else "no GPU"
    inf = inference_rows(args.presets, args.points)
    tr = training_rows(args.presets, args.points, args.batch)
    env = env_rows(args.episodes) if DEVICE.type == "cpu" else ["| (left out: measured on the CPU) | | |"]
    bf16 = bf16_section(args.presets, args.points, args.batch)
    text = f"""# Performance

Machine: {cpu}, {torch.get_num_threads()} threads, {gpu}, torch {torch.__version__}, float32.
Made by `.venv/bin/python benchmarks/performance.py{_device_flag()} --presets {' '.join(args.presets)} --points {args.points}`
(medians; untrained weights, which do not change the cost).

## Inference: `predict_action_chunk`

Floor = encoder + aligner (bridge only) + NFE U-Net forward passes, timed at the same batch in the same
repetition as the total. Overhead = median over repetitions of total / floor - 1: the sampler's own
arithmetic and noise, normalisation and input checks.

| U-Net | batch | head | NFE | total ms | encoder ms | aligner ms | U-Net ms (one pass) | floor ms | overhead |
|---|---|---|---|---|---|---|---|---|---|
{chr(10).join(inf)}

## Training throughput (batch {args.batch}, {args.points} points, fwd + bwd + AdamW)

Encoder and U-Net are each timed as forward + backward alone; "other" is the rest of a step (the head's
target, loss, aligner, normalisation).

| U-Net | head | batch | samples/s | data loading ms (share) | encoder ms | U-Net ms | optimizer ms | other ms | step ms |
|---|---|---|---|---|---|---|---|---|---|
{chr(10).join(tr)}

## Environment and evaluation

| what | unit | value |
|---|---|---|
{chr(10).join(env)}

## Lower precision

{bf16}
"""
    out = Path(args.out)
    marker = "## Reading the figures"  # the hand-written reading of the figures is kept across reruns
    old = out.read_text() if out.exists() else ""
    if marker in old:
        text += "\n" + old[old.index(marker):]
    out.write_text(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
