"""docs/ablations.md from the ablation cells' result files: per axis, the paper's layout, the paper's numbers on
its own tasks, each variant's difference to the default with its interval, and a plot."""

from __future__ import annotations

import dataclasses
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from bridgepolicy.ablations import Axis
from bridgepolicy.bench import Cell, Suite, cell_config, load_results
from bridgepolicy.bench_report import (
    compute_cost, dataset_fingerprints, difference_interval, evaluation_words, fmt_seeds, seed_spread_difference,
    paper_ablations, pooled_successes, table_row, write_page,
)
from bridgepolicy.viz import figure

TEXT = {
    "differences": (
        "The difference to the default: each entry is a variant's final success minus the default's ({default}), "
        "within the same row: per task "
        "with the episodes pooled over seeds (Newcombe's 95% interval, which leaves out the spread between "
        "training seeds), and over the tasks with a 95% interval that counts that spread (Welch, as in "
        "results.md; - where a task has fewer than 2 seeds on a side). **Bold**: the interval excludes 0."
    ),
    "float32": (
        "The ablations run on the fast path; cpu8 ran the same cells (task, method, seed, data, budget) in float32. "
        "Here, per method, the unswept cells done on both against each other: the fast path's check "
        "([performance.md](performance.md#the-fast-path-against-float32)) found DP3's seed-0 cells lower on it "
        "than in float32 and BridgePolicy's not, which would make BridgePolicy-DP3 contrasts on the fast path "
        "lean to BridgePolicy; these pairs say whether that holds over more seeds. **Bold**: the interval "
        "excludes 0."
    ),
    "rows_contrast": (
        "{first} minus {second} at each column over the tasks, with the spread between seeds (as above)."
    ),
}


def axis_records(axis: Axis, records: dict[str, dict[str, Any]]) -> dict[tuple[str, str, str], list[dict]]:
    """(task, row, column) -> the records of the axis's cells done, one per seed."""
    out: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    variant_of = {(v.method, v.label, v.sweep): v for v in axis.variants}
    for cell in axis.cells():
        rec = records.get(cell.id)
        if rec is not None:
            v = variant_of[(cell.method, cell.label, cell.sweep)]
            out[(cell.task, v.row, v.column)].append(rec)
    return out


def _rates(recs: list[dict]) -> list[float]:
    return [r["final_success_rate"] for r in recs if r.get("final_success_rate") is not None]


def _interval_text(d: float, lo: float, hi: float) -> str:
    text = f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]"
    return f"**{text}**" if lo > 0 or hi < 0 else text


def _columns(axis: Axis) -> list[str]:
    return list(dict.fromkeys(v.column for v in axis.variants))


def _paired(table, axis: Axis, row_a: str, col_a: str, row_b: str, col_b: str) -> tuple[list[str], str]:
    """(per-task pooled differences, the over-tasks difference) of (row_a, col_a) minus (row_b, col_b)."""
    cells, ours, theirs = [], {}, {}
    for task in axis.tasks:
        a, b = table.get((task, row_a, col_a), []), table.get((task, row_b, col_b), [])
        if not a or not b:
            cells.append("-")
            continue
        cells.append(_interval_text(*difference_interval(*pooled_successes(a), *pooled_successes(b))))
        ours[task], theirs[task] = _rates(a), _rates(b)
    over = "-"
    if len(ours) == len(axis.tasks):
        est = seed_spread_difference(ours, theirs)
        over = _interval_text(*est) if est is not None else "-"
    return cells, over


def axis_section(axis: Axis, records: dict[str, dict[str, Any]], img_dir: Path) -> list[str]:
    table = axis_records(axis, records)
    columns, rows = _columns(axis), axis.rows
    n_cells = len(axis.cells())
    done = sum(len(v) for v in table.values())
    seeds = "/".join(map(str, axis.seeds))
    lines = [f"## {axis.title} (`ablate-{axis.name}`)", "", axis.question, "",
             f"Cells done: {done} of {n_cells} ({len(axis.tasks)} tasks x {len(axis.variants)} variants x seeds "
             f"{seeds}). Final success, mean ± std over seeds (n); the default is **{axis.default}**."
             + (f" The paper: {axis.paper}." if axis.paper else " The paper has no such table."), ""]
    first = ["task", *(["method"] if len(rows) > 1 else [])]
    lines += [table_row([*first, *columns]), "|---" * (len(first) + len(columns)) + "|"]
    for row in rows:
        for task in axis.tasks:
            entries = [fmt_seeds(_rates(table.get((task, row, col), []))) for col in columns]
            lines.append(table_row([task, *([row] if len(rows) > 1 else []), *entries]))
        means = []
        for col in columns:
            per_task = [np.mean(v) for t in axis.tasks if (v := _rates(table.get((t, row, col), [])))]
            means.append(f"{np.mean(per_task):.2f}" if len(per_task) == len(axis.tasks) else "-")
        lines.append(table_row([f"mean of the {len(axis.tasks)} tasks", *([row] if len(rows) > 1 else []), *means]))
    paper = paper_ablations().get(axis.name)
    if paper:
        lines += ["", f"The paper's numbers ({paper['table']}; its tasks and budget, 3000 epochs):", "",
                  table_row(["paper task", *columns]), "|---" * (1 + len(columns)) + "|"]
        for task, values in paper["tasks"].items():
            lines.append(table_row([task, *(f"{values[c]:.2f}" if c in values else "-" for c in columns)]))
    lines += ["", TEXT["differences"].format(default=axis.default), "",
              table_row([*first[1:], "variant", *axis.tasks, "over the tasks"]),
              "|---" * (len(first) + len(axis.tasks) + 1) + "|"]
    for row in rows:
        for col in columns:
            if col == axis.default:
                continue
            cells, over = _paired(table, axis, row, col, row, axis.default)
            lines.append(table_row([*([row] if len(rows) > 1 else []), col, *cells, over]))
    if len(rows) == 2:
        lines += ["", TEXT["rows_contrast"].format(first=rows[0], second=rows[1]), "",
                  table_row(["column", *axis.tasks, "over the tasks"]), "|---" * (len(axis.tasks) + 2) + "|"]
        for col in columns:
            cells, over = _paired(table, axis, rows[0], col, rows[1], col)
            lines.append(table_row([col, *cells, over]))
    if done:
        png = img_dir / f"ablation_{axis.name}.png"
        _plot(axis, table, png)
        lines += ["", f"![{axis.title}](img/{png.name})"]
    return lines + [""]


def _numeric(columns: list[str]) -> list[float] | None:
    try:
        return [float(c) for c in columns]
    except ValueError:
        return None


def _plot(axis: Axis, table, png: Path) -> None:
    """A numeric axis of three or more values (alpha, demonstrations, sampling steps): success against the value,
    a line per task (and row); otherwise bars per column (mean over seeds), a circle per seed, grouped by task."""
    columns, rows = _columns(axis), axis.rows
    values = _numeric(columns)
    if values is not None and len(values) >= 3:
        return _plot_lines(axis, table, png, values)
    groups = [(t, r) for r in rows for t in axis.tasks]
    width = 0.8 / len(columns)
    x = np.arange(len(groups))
    with figure(png, (max(7, 1.1 * len(groups) + 2), 4.2)) as (fig, ax):
        for i, col in enumerate(columns):
            vals = [_rates(table.get((t, r, col), [])) for t, r in groups]
            ax.bar(x + i * width, [np.mean(v) if v else np.nan for v in vals], width, label=col,
                   edgecolor="black" if col == axis.default else None, linewidth=1.2 if col == axis.default else 0)
            pts = [(x[j] + i * width, v) for j, vs in enumerate(vals) for v in vs]
            if pts:
                ax.plot(*zip(*pts), "o", ms=3, mfc="white", mec="black", mew=0.5,
                        label="each seed" if i == 0 else None)
        ax.set_xticks(x + 0.4 - width / 2)
        ax.set_xticklabels([f"{t}\n{r}" if r else t for t, r in groups], fontsize=8)
        ax.set_ylabel("final success rate")
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=7, ncol=min(len(columns) + 1, 6), loc="lower center", bbox_to_anchor=(0.5, 1.0),
                  frameon=False)
        ax.set_title(f"ablate-{axis.name}: final success, mean over seeds (bars) and each seed (circles); the default "
                     "outlined", fontsize=10, pad=30)


def _plot_lines(axis: Axis, table, png: Path, values: list[float]) -> None:
    columns, rows = _columns(axis), axis.rows
    styles = ["-", "--", ":", "-."]
    with figure(png, (7, 4.2)) as (fig, ax):
        for i, row in enumerate(rows):
            for j, task in enumerate(axis.tasks):
                pts = [(x, np.mean(v), len(v)) for x, col in zip(values, columns)
                       if (v := _rates(table.get((task, row, col), [])))]
                if pts:
                    xs, ys, _ = zip(*pts)
                    ax.plot(xs, ys, styles[i % len(styles)], marker="o", ms=4, color=f"C{j}",
                            label=f"{task}" + (f" ({row})" if row else ""))
        ax.set_xscale("log" if min(values) > 0 else "symlog", **({} if min(values) > 0 else {"linthresh": 0.5}))
        ax.set_xticks(values)
        ax.set_xticklabels(columns)
        ax.axvline(values[columns.index(axis.default)], color="grey", lw=0.8, ls=":")
        ax.set_xlabel(axis.title.split(" (")[0])
        ax.set_ylabel("final success rate (mean over seeds)")
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=7, ncol=2, frameon=False)
        ax.set_title(f"ablate-{axis.name}: the default dotted", fontsize=10)


def _borrowed(suite: Suite, records: list[dict[str, Any]], plan: dict[str, Cell]) -> list[str]:
    """The protocol's line on cells whose files another suite made; their configuration must be the one the
    cell has here (but for the run folder), or they are refused."""
    other: dict[str, list[str]] = defaultdict(list)
    for r in records:
        if r["suite"] == suite.results_folder:
            continue
        want = json.loads(json.dumps(dataclasses.asdict(  # as the file holds it (tuples as lists)
            cell_config(suite, plan[r["cell"]], r["config"]["dataset"], r["config"]["out"]))))
        if want != r["config"]:
            diff = sorted(k for k in want if want[k] != r["config"].get(k))
            raise ValueError(f"{r['cell']}: its file comes from suite {r['suite']!r} with another configuration "
                             f"than this suite's ({', '.join(diff)} differ); remove it and run the cell here")
        other[r["suite"]].append(r["cell"])
    return [f"- {len(cells)} {'cell is' if len(cells) == 1 else 'cells are'} suite `{name}`'s, the same cells with "
            f"the same configuration and demonstrations (the files are copied here as they were): "
            f"{', '.join(sorted(cells))};"
            for name, cells in sorted(other.items())]


def against_float32(suite: Suite, records: list[dict[str, Any]], reference: list[dict[str, Any]]) -> list[str]:
    """The section comparing the unswept cells here (fast path) with the same cells of cpu8 (float32): per method,
    the mean paired difference in final success and its 95% t interval."""
    from scipy import stats

    ref = {(r["task"], r["method"], r["seed"]): r for r in reference if not r.get("sweep")}
    lines = ["## The default cells against cpu8's float32 cells", "", TEXT["float32"], "",
             table_row(["method", "pairs", "mean fast - float32", "95% interval", "fast mean", "float32 mean"]),
             "|---|---|---|---|---|---|"]
    found = False
    for method in suite.methods:
        pairs = [(r, ref[k]) for r in records if not r["sweep"] and r["method"] == method
                 and (k := (r["task"], r["method"], r["seed"])) in ref]
        if not pairs:
            continue
        found = True
        diffs = [a["final_success_rate"] - b["final_success_rate"] for a, b in pairs]
        mean = float(np.mean(diffs))
        half = (float(stats.t.ppf(0.975, len(diffs) - 1) * np.std(diffs, ddof=1) / len(diffs) ** 0.5)
                if len(diffs) > 1 else None)
        interval = "-"
        if half is not None:
            interval = f"[{mean - half:+.3f}, {mean + half:+.3f}]"
            interval = f"**{interval}**" if abs(mean) > half else interval
        lines.append(table_row([method, str(len(pairs)), f"{mean:+.3f}", interval,
                                f"{np.mean([a['final_success_rate'] for a, _ in pairs]):.2f}",
                                f"{np.mean([b['final_success_rate'] for _, b in pairs]):.2f}"]))
    return lines + [""] if found else []


def load_ablation_records(results_dirs: list[Path]) -> dict[str, dict[str, Any]]:
    """cell id -> record over the folders (the first folder wins)."""
    seen: dict[str, dict[str, Any]] = {}
    for d in results_dirs:
        for r in load_results(d):
            seen.setdefault(r["cell"], r)
    return seen


def write_ablation_report(suite: Suite, results_dirs: list[Path], out_md: Path) -> Path:
    """docs/ablations.md: a table for each of the suite's ``axes`` (every axis, for the registered suites: they
    share their cells), and, where a ``cpu8`` folder stands beside the first results folder, the default cells
    against cpu8's float32 cells."""
    axes = list(suite.axes)
    records = load_ablation_records(results_dirs)
    plan = {c.id: c for a in axes for c in a.cells()}
    known = set(plan)
    mine = [r for cid, r in records.items() if cid in known]
    _, episodes = evaluation_words(suite)
    fingerprints = dataset_fingerprints([r for r in mine if r["dataset"]["episodes"] == suite.episodes
                                         and r["dataset"]["n_points"] == suite.n_points])
    trained = [r for r in mine if not r.get("evaluates")]
    lines = [
        "# Ablations: which part of BridgePolicy carries its gain", "",
        suite.description, "",
        f"Cells done: {len(mine)} of {len(known)} ({len(trained)} trained, {len(mine) - len(trained)} "
        "evaluation-only). Made by `bridgepolicy bench --suite ablations` (one axis: `--suite ablate-NAME`) and `bridgepolicy "
        "bench-report --suite ablations`; a table with cells missing says how many it holds.", "",
        "## Protocol", "",
        f"- demonstrations: {suite.episodes} expert episodes per task (seeds from 0), {suite.n_points} points, "
        "shared by every variant and seed but where the axis varies them (demonstrations, points);",
        *(["- demonstration fingerprints of those sets: " + ", ".join(f"{t} `{fp}`" for t, fp in fingerprints.items())
           + ";"] if fingerprints else []),
        f"- training: preset `{suite.preset}` with {json.dumps(suite.train)}: the same for every variant; a "
        "variant changes only what its column names;",
        f"- evaluation: {episodes}; **final** success (the last checkpoint) throughout;",
        *_borrowed(suite, mine, plan),
        *compute_cost(suite, trained),
        "- the paper's numbers are on its own tasks (Adroit, DexArt and other MetaWorld tasks) at 3000 epochs; "
        "they are given beside ours for the direction of each effect, not as a target for these cells.",
        "",
    ]
    img_dir = out_md.parent / "img"
    for axis in axes:
        lines += axis_section(axis, records, img_dir)
    float32 = [d.parent / "cpu8" for d in results_dirs if (d.parent / "cpu8").is_dir()]
    if float32:
        lines += against_float32(suite, mine, [r for d in float32[:1] for r in load_results(d)])
    return write_page(out_md, lines)
