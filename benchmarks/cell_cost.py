"""What benchmark cells cost, end to end, on the code before the fast path and on the fast path.

    .venv/bin/python benchmarks/cell_cost.py [--cells dial-turn__BridgePolicy__seed0 dial-turn__DP3__seed0]
        [--paths base fp32 fast-serial fast] [--baseline c815acc] [--root SCRATCH] [--out docs/performance.md]

Each path runs the same cells of cpu8 with ``bridgepolicy bench --suite cpu8 --cell ID ...`` in a fresh process
(the path's settings as one-value ``--sweep``s, so a cell is the suite's cell with those settings and nothing
else changed), into a scratch root; the demonstrations are collected once beforehand and shared.

- ``base``: the code at ``--baseline`` (checked out into the scratch root), in float32 on two threads, one cell
  at a time: what cpu8's cells cost;
- ``fp32``: this code on the same settings (the same numbers as ``base``, bit for bit);
- ``fast-serial``: the fast path's numerics (``bench.FAST_PATH``) on two threads, one cell at a time;
- ``fast``: the fast path as the bench runs it: one thread per cell, as many cells at once as cores.

The machine's minutes per cell are the wall time of the path's bench run over its number of cells: with cells
side by side, each takes longer and two finish together. Writes the section "## A benchmark cell" of
``--out`` (the rest of the file is kept).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bridgepolicy.bench import FAST_PATH

sys.path.insert(0, str(Path(__file__).parent))
from doc_sections import replace_section  # noqa: E402

BASELINE = "c815acc"  # the last commit before the fast path
PATHS: dict[str, dict] = {  # name -> the config values that make it (as --sweep KEY=VALUE) and how it runs
    "base": dict(settings={"precision": "fp32", "threads": 2}, jobs=1, baseline=True),
    "fp32": dict(settings={"precision": "fp32", "threads": 2}, jobs=1),
    "fast-serial": dict(settings={**FAST_PATH, "threads": 2}, jobs=1),
    "fast": dict(settings=dict(FAST_PATH), jobs=os.cpu_count() // FAST_PATH["threads"]),
}
SECTION = "## A benchmark cell"


def checkout(rev: str, root: Path) -> Path:
    """This repository's code at ``rev``, as a detached worktree under ``root``; its package folder."""
    tree = root / f"code-{rev}"
    if not tree.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), rev], check=True, capture_output=True)
    return tree / "src"


def run_path(name: str, cell_ids: list[str], root: Path, baseline: str, reuse: bool = False
             ) -> tuple[list[dict], float | None]:
    """Run the cells on one path; their result records and the wall seconds of the whole bench run (None for a
    path whose cells ``reuse`` took from an earlier run in ``root``)."""
    path = PATHS[name]
    settings = path["settings"]
    sweep = [arg for k, v in settings.items() for arg in ("--sweep", f"{k}={json.dumps(v) if not isinstance(v, str) else v}")]
    env = dict(os.environ)
    if path.get("baseline"):
        env["PYTHONPATH"] = str(checkout(baseline, root))
    work = root / name
    work.mkdir(parents=True, exist_ok=True)
    if not (work / "data").exists():  # the demonstrations collected once, not again
        (work / "data").symlink_to(root / "data")
    cmd = [sys.executable, "-m", "bridgepolicy.cli", "bench", "--suite", "cpu8", "--root", str(work),
           *[a for c in cell_ids for a in ("--cell", c)], *sweep]
    if not path.get("baseline"):
        cmd += ["--jobs", str(path["jobs"])]
    tag = "".join(f"__{k}={v}" for k, v in settings.items())
    files = [work / "results" / "cpu8" / f"{c}{tag}.json" for c in cell_ids]
    if reuse and all(f.exists() for f in files):  # the file's time stands in for a record without its end
        return [{"finished_at": f.stat().st_mtime, **json.loads(f.read_text())} for f in files], None
    if done := [f for f in files if f.exists()]:
        raise SystemExit(f"{done[0]} is there from an earlier run: a cost is the wall time of a run that does every "
                         "cell, so give a --root without it (or none: a new temporary folder), or --reuse-done")
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t0
    if out.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{out.stdout[-3000:]}")
    return [json.loads(f.read_text()) for f in files], wall


def _when(records: list[dict]) -> str:
    """When a path's cells ran: from the first start to the last end, by their records' clocks."""
    import datetime

    start = min(r["finished_at"] - r["cell_seconds"] for r in records)
    end = max(r["finished_at"] for r in records)
    fmt = lambda t: datetime.datetime.fromtimestamp(t, datetime.timezone.utc).strftime("%Y-%m-%d %H:%M")  # noqa: E731
    return f"{fmt(start)} to {fmt(end)[-5:]} UTC"


def cost_row(name: str, records: list[dict], wall: float) -> str:
    """A path's costs: cells at once, threads, training steps per second, evaluation episodes per minute,
    the minutes of a cell and the machine's minutes per cell, and each cell's final success."""
    def med(f):
        return statistics.median(f(r) for r in records)

    train_s = med(lambda r: r["train_seconds"])
    eval_s = med(lambda r: r["cell_seconds"] - r["train_seconds"])  # two evaluations, checkpoints, start-up
    episodes = records[0]["config"]["eval"]["episodes"] * (1 + len(records[0]["evaluations"]))
    steps = records[0]["config"]["steps"]
    at_once = PATHS[name]["jobs"]
    finals = " / ".join(f"{r['final_success_rate']:.2f}" for r in records)
    return (f"| {name} | {at_once} | {PATHS[name]['settings']['threads']} | {steps / train_s:.2f} | "
            f"{60 * episodes / eval_s:.1f} | {train_s / 60:.1f} | {eval_s / 60:.1f} | {med(lambda r: r['cell_seconds']) / 60:.1f} | "
            f"{wall / len(records) / 60:.2f} | {finals} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", nargs="+", default=["dial-turn__BridgePolicy__seed0", "dial-turn__DP3__seed0"],
                    help="cells of cpu8 run on every path (as many as the cores, so that the fast path fills them)")
    ap.add_argument("--paths", nargs="+", default=["base", "fast-serial", "fast"], choices=list(PATHS))
    ap.add_argument("--baseline", default=BASELINE, help="the commit whose code the base path runs")
    ap.add_argument("--out", default="docs/performance.md")
    ap.add_argument("--root", help="scratch folder (default: a new temporary one); it must not hold these cells "
                    "done already (their demonstrations are reused), unless --reuse-done")
    ap.add_argument("--reuse-done", action="store_true", help="take a path whose cells are all done in --root from "
                    "its records (a run that stopped part way), and say so in the table")
    args = ap.parse_args()
    from bridgepolicy.bench import dataset_for, get_suite

    root = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="cell_cost_"))
    root.mkdir(parents=True, exist_ok=True)
    for task in sorted({c.split("__")[0] for c in args.cells}):  # collected once, outside every timing
        dataset_for(get_suite("cpu8"), task, root / "data")
    rows, walls, reused = [], {}, []
    for name in args.paths:
        records, wall = run_path(name, args.cells, root, args.baseline, args.reuse_done)
        if wall is None:  # an earlier run's: its cells ran one after the other, or side by side with a span
            reused.append(f"`{name}` ({_when(records)})")
            wall = (max(r["finished_at"] for r in records) - min(r["started_at"] for r in records)
                    if PATHS[name]["jobs"] > 1 else sum(r["cell_seconds"] for r in records))
        else:
            records = [{"finished_at": time.time(), **r} for r in records]  # the base code writes no times
            print(f"{name}: {_when(records)}", flush=True)
        walls[name] = wall
        rows.append(cost_row(name, records, walls[name]))
        print(rows[-1], flush=True)
    first, last = args.paths[0], args.paths[-1]
    lines = [
        f"Made by `.venv/bin/python benchmarks/cell_cost.py --cells {' '.join(args.cells)} --paths "
        f"{' '.join(args.paths)}{' --reuse-done' if args.reuse_done else ''}`: the cells of `cpu8` (2000 steps, batch 64, 256 points, evaluations of 20 "
        "episodes at step 1000 and at the end), each path's run by one `bridgepolicy bench` in a fresh process, one "
        "path after the other. `base` is the code at commit " + args.baseline + " in float32 (what cpu8's cells "
        "cost), `fast` the fast path as the bench runs it (see the script's docstring for the others). "
        "\"evaluation\" is everything in a cell but its training steps (two evaluations, checkpoints, start-up); "
        "\"machine min per cell\" is the wall time of the path's bench run over its cells; the other columns are "
        "medians over the cells.",
        "",
        "| path | cells at once | threads per cell | training steps/s | evaluation episodes/min | training min | "
        "evaluation min | cell min | machine min per cell | final success |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"`{last}` against `{first}`: {walls[first] / walls[last]:.2f}x the cells per hour.",
        "",
    ]
    if reused:
        lines[-1:-1] = [f"Paths from an earlier invocation in the same scratch folder: {', '.join(reused)}; their "
                        "machine minutes are the sum of their cells' seconds (one at a time) or the span of their cells "
                        "(side by side), not a process's wall time.", ""]
    print(lines[-2], flush=True)
    out = replace_section(args.out, SECTION, "\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
