"""Does the fast path give cpu8's results? Its cells (suite ``cpu8-fast``: cpu8's seed-0 cells of BridgePolicy and
DP3 on ``bench.FAST_PATH``) against the same cells of cpu8, made in float32, pair by pair.

    .venv/bin/bridgepolicy bench --suite cpu8-fast        # 16 cells, two at a time on two cores
    .venv/bin/python benchmarks/equivalence.py [--out docs/performance.md]

The fast path passes when the mean of the paired differences in final success (fast - float32) lies within
+-0.05 and every fast cell's final success lies within the 95% Wilson interval of its float32 cell's 20
episodes. Writes the section "## The fast path against float32" of ``--out`` (the rest is kept).
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from scipy import stats

from bridgepolicy.bench import CellCosts, get_suite, load_results
from bridgepolicy.bench_report import dataset_fingerprints
from bridgepolicy.evaluate import wilson_interval

sys.path.insert(0, str(Path(__file__).parent))
from doc_sections import replace_section  # noqa: E402

HEADING = "## The fast path against float32"
MARGIN = 0.05  # the largest mean paired difference that counts as the same results


def pairs(results: Path) -> list[tuple[dict, dict]]:
    """(float32 record, fast record) for every cell of cpu8-fast that is done, in the suite's order."""
    fast_suite = get_suite("cpu8-fast")
    ref = {(r["task"], r["method"], r["seed"]): r for r in load_results(results / "cpu8")}
    fast = {(r["task"], r["method"], r["seed"]): r for r in load_results(results / fast_suite.name)}
    keys = [(t, m, s) for s in fast_suite.seeds for t in fast_suite.tasks for m in fast_suite.methods]
    missing = [k for k in keys if k in fast and k not in ref]
    if missing:
        raise SystemExit(f"cpu8 has no float32 cell for {missing[0]}: the comparison needs both")
    matched = [(ref[k], fast[k]) for k in keys if k in fast]
    known = dataset_fingerprints(list(ref.values()))  # each task's, from the cpu8 cells that record one
    for _, b in matched:
        theirs, ours = known.get(b["task"]), b["dataset"].get("sha256")
        if theirs is None or ours != theirs:
            raise SystemExit(f"{b['task']}: the fast cell's demonstrations ({ours}) are not known to be cpu8's "
                             f"({theirs}): the cells are not comparable")
    return matched


def t_half(diffs: list[float]) -> float:
    """The half width of the 95% t interval of the mean of paired differences (two or more)."""
    return float(stats.t.ppf(0.975, len(diffs) - 1) * statistics.stdev(diffs) / len(diffs) ** 0.5)


def mean_interval(diffs: list[float]) -> str:
    """The words for the 95% t interval of the mean of paired differences ("" for one pair)."""
    if len(diffs) < 2:
        return ""
    mean, half = statistics.fmean(diffs), t_half(diffs)
    return f", 95% interval [{mean - half:+.3f}, {mean + half:+.3f}] (t over the {len(diffs)} pairs)"


def section(matched: list[tuple[dict, dict]], n_cells: int) -> str:
    rows, diffs, outside = [], [], []
    for ref, fast in matched:
        n = ref["config"]["eval"]["episodes"]
        lo, hi = wilson_interval(round(ref["final_success_rate"] * n), n)
        d = fast["final_success_rate"] - ref["final_success_rate"]
        inside = lo - 1e-9 <= fast["final_success_rate"] <= hi + 1e-9
        diffs.append(d)
        if not inside:
            outside.append(f"{ref['task']} {ref['method']}")
        rows.append(f"| {ref['task']} | {ref['method']} | {ref['final_success_rate']:.2f} | [{lo:.2f}, {hi:.2f}] | "
                    f"{fast['final_success_rate']:.2f} | {d:+.2f} | {'yes' if inside else '**no**'} | "
                    f"{ref['best5_success_rate']:.2f} | {fast['best5_success_rate']:.2f} |")
    mean, interval = statistics.fmean(diffs), mean_interval(diffs)
    per_method, moved = [], []
    for method in dict.fromkeys(ref["method"] for ref, _ in matched):
        own = [d for (ref, _), d in zip(matched, diffs) if ref["method"] == method]
        per_method.append(f"{method} {statistics.fmean(own):+.3f}{mean_interval(own)}")
        if len(own) > 1 and abs(statistics.fmean(own)) > t_half(own):
            moved.append(f"{method}'s ({statistics.fmean(own):+.3f})")
    caveat = (f"The interval of {' and '.join(moved)} excludes 0: the fast path moved that method's final success "
              "on these tasks, so a comparison between the methods on the fast path can differ from the same "
              "comparison in float32 by about as much; suites on the fast path say so where they compare them."
              if moved else "No method's interval excludes 0.")
    passed = abs(mean) <= MARGIN and not outside and len(matched) == n_cells
    verdict = ("**The fast path passes**" if passed else
               f"**Not yet decided**: {n_cells - len(matched)} cells to go" if len(matched) < n_cells and
               abs(mean) <= MARGIN and not outside else
               "**The fast path fails**")
    fasts = [f for _, f in matched]
    at_once = CellCosts.of(fasts).cells_at_once
    lines = [
        f"Made by `.venv/bin/bridgepolicy bench --suite cpu8-fast` ({len(matched)} of {n_cells} cells done) and "
        "`.venv/bin/python benchmarks/equivalence.py`: cpu8's seed-0 cells of BridgePolicy and DP3 trained again on "
        f"the fast path ({fasts[0]['config']['precision']}, {'fused' if fasts[0]['config']['fused_adamw'] else 'looped'} AdamW, "
        f"{fasts[0]['config']['threads']} thread per cell, {at_once} cells at a time), each against the same cell "
        "of cpu8 (float32, two threads, one cell at a time; the same data, seed and evaluation episodes). The float32 "
        "cell's interval is the 95% Wilson interval of its 20 final episodes.",
        "",
        "| task | method | float32 final | its 95% interval | fast final | fast - float32 | inside | float32 best5 | fast best5 |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        f"Mean paired difference in final success (fast - float32): {mean:+.3f}{interval}; the margin is "
        f"+-{MARGIN}. Fast cells outside their float32 cell's interval: {', '.join(outside) or 'none'}. {verdict}.",
        "",
        f"By method (not part of the criterion): {'; '.join(per_method)}. {caveat}",
        "",
        "What the paths cost is measured side by side on one day under \"A benchmark cell\"; these cells' own "
        "seconds are not a timing (the machine did other work while they ran).",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--results", default="benchmarks/results", help="the folder holding cpu8/ and cpu8-fast/")
    ap.add_argument("--out", default="docs/performance.md")
    args = ap.parse_args()
    suite = get_suite("cpu8-fast")
    matched = pairs(Path(args.results))
    if not matched:
        raise SystemExit("no cell of cpu8-fast is done yet: run `bridgepolicy bench --suite cpu8-fast` first")
    body = section(matched, len(suite.tasks) * len(suite.methods) * len(suite.seeds))
    print(body)
    replace_section(args.out, HEADING, body)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
