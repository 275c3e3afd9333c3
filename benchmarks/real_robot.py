"""Latency figures for docs/real-robot.md: a ZED-2i-sized frame to the policy's cloud, and the policy
server's round trip at batch 1.

    .venv/bin/python benchmarks/real_robot.py [--presets cpu paper] [--points 2048] [--out docs/real-robot.md]

The frame is synthetic (a table 1 m below the camera with boxes on it, 3% of the readings invalid) at
the ZED-2i's 672 x 376 = 252,672 pixels; the geometry does not change the cost much, the number of
points the crop keeps does. The server is ``bridgepolicy serve`` in a process of its own on a loopback
port; the client sends msgpack requests one after another, as a control loop does. Weights are untrained (the cost is the same).
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bridgepolicy import pointcloud as pcl
from bridgepolicy.camera import DepthCamera, calibration_from_dict
from bridgepolicy.policies import make_policy
from bridgepolicy.serving import PolicyClient, pack

sys.path.insert(0, str(Path(__file__).parent))
from performance import timed as seconds  # noqa: E402  (median seconds, the figures' one timer)

W, H = 672, 376
START, END = "<!-- benchmarks/real_robot.py: start -->", "<!-- benchmarks/real_robot.py: end -->"


def zed_frame(seed: int = 0) -> tuple[np.ndarray, dict]:
    """Depth (H, W) in metres and the calibration: an OpenCV camera 1 m above the table, looking down."""
    rng = np.random.default_rng(seed)
    fx = fy = 265.0
    K = [[fx, 0, (W - 1) / 2], [0, fy, (H - 1) / 2], [0, 0, 1]]
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    xr, yr = (u - K[0][2]) / fx, (v - K[1][2]) / fy
    depth = np.ones((H, W))
    for _ in range(8):  # boxes: a top face at height h over a footprint
        cx, cy, s, h = rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.04, 0.12), rng.uniform(0.03, 0.2)
        d = 1.0 - h
        on = (np.abs(xr * d - cx) < s) & (np.abs(yr * d - cy) < s)
        depth[on] = np.minimum(depth[on], d)
    depth += rng.normal(0, 0.002, depth.shape)  # sensor noise (the crop starts 5 sigma above the table)
    depth[rng.uniform(size=depth.shape) < 0.03] = np.nan
    calib = dict(intrinsics=K, cam_to_base=pcl.pose_matrix([0.5, 0, 1.0], [[1, 0, 0], [0, -1, 0], [0, 0, -1]]).tolist(),
                 crop_low=[-0.1, -0.45, 0.01], crop_high=[1.1, 0.45, 0.4], depth_range=[0.2, 3.0])
    return depth, calib


def timed(fn, reps: int) -> float:
    """Median milliseconds of fn() over reps calls, after one warm-up call."""
    return 1e3 * seconds(fn, reps, warmup=1)


def camera_rows(n_points: int, reps: int) -> list[str]:
    depth, raw = zed_frame()
    rows = []
    for fps in ("bucket", "exact"):
        camera = DepthCamera(calibration_from_dict({**raw, "n_points": n_points, "fps": fps}))
        base, _ = camera.base_points(depth=depth)
        kept = pcl.crop(base, camera.calibration.crop_low, camera.calibration.crop_high)
        t_unproject = timed(lambda: camera.base_points(depth=depth), reps)
        t_crop = timed(lambda: pcl.crop(base, camera.calibration.crop_low, camera.calibration.crop_high), reps)
        t_fps = timed(lambda: pcl.farthest_point_sample(kept, n_points, fps), reps)
        t_total = timed(lambda: camera.cloud(depth=depth), reps)
        rows.append(f"| depth image | {fps} | {H * W:,} | {len(base):,} | {len(kept):,} | {n_points} | "
                    f"{t_unproject:.1f} | {t_crop:.1f} | {t_fps:.1f} | {t_total:.1f} | {1e3 / t_total:.0f} |")
    # the ZED SDK's organised XYZ cloud (camera frame, OpenCV axes) instead of the depth image
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    K = np.asarray(raw["intrinsics"])
    xyz = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1).astype(np.float32)
    camera = DepthCamera(calibration_from_dict({**raw, "n_points": n_points}))
    base, _ = camera.base_points(points=xyz)
    kept = pcl.crop(base, camera.calibration.crop_low, camera.calibration.crop_high)
    t_unproject = timed(lambda: camera.base_points(points=xyz), reps)
    t_crop = timed(lambda: pcl.crop(base, camera.calibration.crop_low, camera.calibration.crop_high), reps)
    t_fps = timed(lambda: pcl.farthest_point_sample(kept, n_points, "bucket"), reps)
    t_total = timed(lambda: camera.cloud(points=xyz), reps)
    rows.append(f"| organised cloud | bucket | {H * W:,} | {len(base):,} | {len(kept):,} | {n_points} | "
                f"{t_unproject:.1f} | {t_crop:.1f} | {t_fps:.1f} | {t_total:.1f} | {1e3 / t_total:.0f} |")
    return rows


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve_process(checkpoint: Path, port: int):
    """``bridgepolicy serve`` in a process of its own, as on the robot's computer."""
    cmd = [sys.executable, "-m", "bridgepolicy.cli", "serve", str(checkpoint), "--port", str(port), "--warmup", "3",
           "--threads", "2", "--log-every", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in proc.stdout:
            if line.startswith("serving"):
                break
        else:
            raise RuntimeError(f"the server exited with code {proc.wait()}")
        yield proc
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(30)


def server_row(preset: str, n_points: int, requests: int, tmp: Path) -> str:
    torch.manual_seed(0)
    policy = make_policy("bridge", unet=preset, n_points=n_points)
    g = torch.Generator().manual_seed(1)
    policy.fit_normalizer({"observation.state": torch.randn(64, 9, generator=g),
                           "observation.point_cloud": torch.randn(64, n_points, 3, generator=g),
                           "action": torch.randn(64, 4, generator=g)})
    policy.eval().save_pretrained(tmp / preset)
    rng = np.random.default_rng(0)
    obs = {"observation.state": rng.standard_normal((2, 9)).astype(np.float32),
           "observation.point_cloud": rng.standard_normal((2, n_points, 3)).astype(np.float32)}
    del policy
    port = free_port()
    with serve_process(tmp / preset, port), PolicyClient(f"ws://127.0.0.1:{port}") as client:
        client.infer(obs)
        lat, infer = [], []
        t0 = time.perf_counter()
        for _ in range(requests):
            t = time.perf_counter()
            reply = client.infer(obs)
            lat.append((time.perf_counter() - t) * 1e3)
            infer.append(reply["timing"]["infer_ms"])
        wall = time.perf_counter() - t0
    # the same inference called directly, in a fresh process (as the server runs it: one process, its main thread)
    direct = float(subprocess.run([sys.executable, __file__, "--direct", str(tmp / preset), str(max(3, requests // 2))],
                                  capture_output=True, text=True, check=True).stdout.split()[-1])
    p50, p99 = np.percentile(lat, [50, 99])
    size = len(pack({**obs, "id": 0})) / 1024
    return (f"| {preset} | {n_points} | {size:.0f} KiB | {requests} | {requests / wall:.2f} | {p50:.1f} | {p99:.1f} | "
            f"{np.median(infer):.1f} | {direct:.1f} | {p50 - np.median(infer):.1f} |")


def direct_call(checkpoint: str, reps: int) -> None:
    """Print the median ms of predict_action_chunk at batch 1 for a saved policy."""
    from bridgepolicy.policies import load_policy

    torch.set_num_threads(2)
    policy = load_policy(checkpoint)
    c = policy.config
    obs = {"observation.state": torch.randn(1, c.n_obs_steps, c.state_dim),
           "observation.point_cloud": torch.randn(1, c.n_obs_steps, c.n_points, c.point_channels)}
    timed(lambda: policy.predict_action_chunk(obs), 2)  # the first calls of a shape are slow
    print(f"{timed(lambda: policy.predict_action_chunk(obs), reps):.2f}")


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--direct":
        return direct_call(sys.argv[2], int(sys.argv[3]))
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--requests", type=int, default=40, help="requests per preset (a fifth of it for paper)")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--out", default="docs/real-robot.md")
    args = ap.parse_args()
    # This process only builds the checkpoints and runs the client: one torch thread, so that no idle
    # OpenMP workers of its own compete with the server process for the cores.
    torch.set_num_threads(1)
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    lines = [
        START,
        f"Machine: {cpu}, 2 torch threads in the server, torch {torch.__version__}, float32, no GPU. "
        f"Made by `.venv/bin/python benchmarks/real_robot.py --presets {' '.join(args.presets)} --points {args.points}` "
        "(medians).",
        "",
        f"**Camera frame to policy input** ({W} x {H} frame, the ZED-2i's 252,672 points; FPS to {args.points}):",
        "",
        "| input | FPS | pixels | valid | after crop | sampled | unproject + transform ms | crop ms | FPS ms | total ms | frames/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        *camera_rows(args.points, args.reps),
        "",
        "**Policy server round trip** (BridgePolicy, 10 NFE, batch 1, loopback WebSocket, one request at a time):",
        "",
        "| U-Net | points | request | requests | requests/s | p50 ms | p99 ms | server inference ms | direct call ms | transport + checks ms |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            n = args.requests if preset != "paper" else max(5, args.requests // 5)
            lines.append(server_row(preset, args.points, n, Path(tmp)))
            print(lines[-1], flush=True)
    lines.append(END)
    block = "\n".join(lines)
    print(block)
    out = Path(args.out)
    if out.is_file() and START in out.read_text():
        text = re.sub(re.escape(START) + ".*?" + re.escape(END), lambda _: block, out.read_text(), flags=re.S)
        out.write_text(text)
        print(f"updated {out}")


if __name__ == "__main__":
    main()
