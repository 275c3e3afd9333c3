"""What one benchmark cell costs, end to end, on today's path and on candidate fast paths.

    .venv/bin/python benchmarks/cell_cost.py [--cells dial-turn__BridgePolicy__seed0] [--paths fp32 bf16]
        [--throughput-cells dial-turn__BridgePolicy__seed0 dial-turn__DP3__seed0] [--out docs/performance.md]

Each cell is run by ``bridgepolicy bench --cell ID`` in a fresh process, into a scratch root, with the
path's settings as a one-value ``--sweep`` (so the cell is the suite's cell with those settings and
nothing else changed); the demonstrations are collected once beforehand and shared. Paths alternate
(A, B, A, B, ...) so that drift in the machine's speed hits both alike.

Then the bench's throughput on the whole machine: the same cells one after the other with 2 torch
threads each, against two at a time side by side with 1 thread each, in cells per hour.

Writes the section "## A benchmark cell" of ``--out`` (the rest of the file is kept).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PATHS = {  # name -> the config values that make it (as --sweep KEY=VALUE)
    "fp32": {"precision": "fp32"},
    "bf16": {"precision": "bf16"},
}
SECTION, NEXT = "## A benchmark cell\n", "\n## "


def run_cells(cell_ids: list[str], root: Path, settings: dict[str, object], parallel: bool = False) -> list[dict]:
    """Run cells of cpu8 with ``settings``, one after the other or all at once; their result records."""
    sweep = [arg for k, v in settings.items() for arg in ("--sweep", f"{k}={json.dumps(v) if not isinstance(v, str) else v}")]
    procs, records = [], []
    for cell in cell_ids:
        cmd = [sys.executable, "-m", "bridgepolicy.cli", "bench", "--suite", "cpu8", "--root", str(root),
               "--cell", cell, *sweep]
        env = {**os.environ, "OMP_NUM_THREADS": str(settings.get("threads", 2))}
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        if parallel:
            procs.append((proc, cmd))
        else:
            _wait(proc, cmd)
    for proc, cmd in procs:
        _wait(proc, cmd)
    tag = "".join(f"__{k}={v}" for k, v in settings.items())
    for cell in cell_ids:
        records.append(json.loads((root / "results" / "cpu8" / f"{cell}{tag}.json").read_text()))
    return records


def _wait(proc: subprocess.Popen, cmd: list[str]) -> None:
    out, _ = proc.communicate()
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out[-3000:]}")


def cost_row(path: str, rec: dict) -> str:
    """One cell's costs: training steps per second, evaluation episodes per minute, cell minutes."""
    steps, train_s = rec["config"]["steps"], rec["train_seconds"]
    eval_s = rec["cell_seconds"] - train_s  # periodic and final evaluations, checkpoints, start-up
    episodes = rec["config"]["eval"]["episodes"] * (1 + len(rec["evaluations"]))
    return (f"| {rec['cell'].split('__')[0]} {rec['method']} | {path} | {steps / train_s:.2f} | "
            f"{60 * episodes / eval_s:.1f} | {train_s / 60:.1f} | {eval_s / 60:.1f} | {rec['cell_seconds'] / 60:.1f} | "
            f"{rec['final_success_rate']:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", nargs="+", default=["dial-turn__BridgePolicy__seed0"], help="cells timed on each path")
    ap.add_argument("--throughput-cells", nargs="+", default=["dial-turn__BridgePolicy__seed0", "dial-turn__DP3__seed0"],
                    help="cells run one after the other, then side by side")
    ap.add_argument("--paths", nargs="+", default=["fp32", "bf16"], choices=sorted(PATHS))
    ap.add_argument("--out", default="docs/performance.md")
    ap.add_argument("--no-throughput", action="store_true", help="skip the side-by-side comparison")
    ap.add_argument("--root", help="scratch folder (default: a new temporary one); cells already done there "
                    "are not run again, their result files keep their own timings")
    args = ap.parse_args()
    from bridgepolicy.bench import dataset_for, get_suite

    root = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="cell_cost_"))
    tasks = sorted({c.split("__")[0] for c in args.cells + args.throughput_cells})
    for task in tasks:  # collected once, outside every timing
        dataset_for(get_suite("cpu8"), task, root / "data")
    rows = []
    for cell in args.cells:
        for path in args.paths:  # alternating within each cell
            rec = run_cells([cell], root, PATHS[path])[0]
            rows.append(cost_row(path, rec))
            print(rows[-1], flush=True)
    lines = [
        SECTION,
        f"Made by `.venv/bin/python benchmarks/cell_cost.py --cells {' '.join(args.cells)} --paths "
        f"{' '.join(args.paths)}"
        + (" --no-throughput" if args.no_throughput else f" --throughput-cells {' '.join(args.throughput_cells)}")
        + "`: each cell of `cpu8` (2000 steps, batch 64, 256 points, evaluations of 20 episodes "
        "at step 1000 and at the end) run by `bridgepolicy bench --cell` in a fresh process, the paths alternating. "
        "\"evaluation\" is everything in the cell but the training steps (two evaluations, checkpoints, start-up).",
        "",
        "| cell | path | training steps/s | evaluation episodes/min | training min | evaluation min | cell min | final success |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]
    if not args.no_throughput:
        for sub in ("serial", "parallel"):  # the demonstrations collected above, not collected again
            (root / sub).mkdir(exist_ok=True)
            if not (root / sub / "data").exists():
                (root / sub / "data").symlink_to(root / "data")
        t0 = time.perf_counter()
        run_cells(args.throughput_cells, root / "serial", {"precision": "fp32", "threads": 2})
        serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        run_cells(args.throughput_cells, root / "parallel", {"precision": "fp32", "threads": 1}, parallel=True)
        parallel = time.perf_counter() - t0
        n = len(args.throughput_cells)
        lines += [f"The bench's throughput on this machine: the {n} cells one after the other with 2 torch threads "
                  f"each took {serial / 60:.1f} min ({3600 * n / serial:.1f} cells per hour); side by side with 1 "
                  f"thread each, {parallel / 60:.1f} min ({3600 * n / parallel:.1f} cells per hour, "
                  f"{serial / parallel:.2f}x).", ""]
        print(lines[-2], flush=True)
    out = Path(args.out)
    text = out.read_text() if out.exists() else "# Performance\n"
    section = "\n".join(lines)
    if SECTION in text:
        start = text.index(SECTION)
        end = text.find(NEXT, start + len(SECTION))
        text = text[:start] + section + (text[end:] if end >= 0 else "")
    else:
        text = text.rstrip() + "\n\n" + section
    out.write_text(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
