"""docs/ablations.md from the ablation cells' result files: per axis, the paper's layout, the paper's numbers on
its own tasks, each variant's difference to the default with its interval, and a plot."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from bridgepolicy.ablations import Axis, Variant
from bridgepolicy.bench import Cell, Suite, cell_config, is_data_key, load_results
from bridgepolicy.bench_report import (
    compute_cost, dataset_fingerprints, difference_interval, evaluation_words, fmt_seeds, seed_spread_difference,
    paper_ablations, pooled_successes, table_row, write_page,
)
from bridgepolicy.viz import figure

TEXT = {
    "differences": (
        "The difference to the default: each entry is a variant's final success minus the default's ({default}), "
        "within the same row, on the seeds both have (a seed that one of the two lacks is left out): per task "
        "with the episodes pooled over those seeds (Newcombe's 95% interval, which leaves out the spread between "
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


def as_evaluated(axis: Axis, records: dict[str, dict[str, Any]]) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """For an evaluation-only axis, the records with each default cell standing for the policy its evaluations
    read, and what differs from the files, in words. A new machine has lost the policies of the runs before it, so
    an evaluation trains its source again first (its result file stays); trained again on another CPU, the policy
    can come out otherwise. Each evaluation's record keeps the final success at the default of the policy it
    evaluated (``source_policy_final_success_rate``): where that is not its source file's, a copy of the file with
    that success stands in, so that every setting is set against the policy it evaluated."""
    if not axis.eval_only:
        return records, []
    read: dict[str, dict[float, list[str]]] = defaultdict(lambda: defaultdict(list))
    for cell in axis.cells():
        if cell.eval_only and (rec := records.get(cell.id)) is not None:
            read[rec["evaluates"]][rec["source_policy_final_success_rate"]].append(cell.id)
    out, differ = dict(records), []
    for source, rates in read.items():
        if len(rates) > 1:
            seen = "; ".join(f"{', '.join(ids)} read one of {rate:.2f}" for rate, ids in rates.items())
            raise ValueError(f"the evaluations of {source} read policies of different final success ({seen}): "
                             "it was trained again between them; remove the result files of those that did not "
                             "read the policy now in its run folder, and run them again")
        (rate,) = rates
        file = records.get(source)
        if file is not None and file["final_success_rate"] != rate:
            out[source] = {**file, "final_success_rate": rate}
            differ.append(f"{file['task']} {file['method']} seed {file['seed']} {rate:.2f} (its file "
                          f"{file['final_success_rate']:.2f})")
    if not differ:
        return out, []
    return out, [f"Column {axis.default} is the final success of the policy that the row's evaluations read: its "
                 "result file's, except for the policies that a new machine had lost and trained again and that came "
                 f"out otherwise; for those ({len(differ)} of the {len(read)} policies evaluated) the one trained "
                 f"again stands in: {'; '.join(differ)}. The differences below set each setting against the policy "
                 "it evaluated.", ""]


def _rates(recs: list[dict]) -> list[float]:
    return [r["final_success_rate"] for r in recs if r.get("final_success_rate") is not None]


def _interval_text(d: float, lo: float, hi: float) -> str:
    text = f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]"
    return f"**{text}**" if lo > 0 or hi < 0 else text


def _columns(axis: Axis) -> list[str]:
    return list(dict.fromkeys(v.column for v in axis.variants))


def _seed_records(table, task: str, row: str, col: str) -> dict[int, dict]:
    """seed -> the record of one table entry's cells that have a final success rate."""
    return {r["seed"]: r for r in table.get((task, row, col), []) if r.get("final_success_rate") is not None}


def _paired(table, axis: Axis, row_a: str, col_a: str, row_b: str, col_b: str) -> tuple[list[str], str]:
    """(per-task pooled differences, the over-tasks difference) of (row_a, col_a) minus (row_b, col_b), paired by
    seed as the reading's contrasts are: a variant run on one good seed is not set against the mean of three."""
    def by_seed(row: str, col: str) -> dict[tuple[str, int], dict]:
        return {(t, seed): r for t in axis.tasks for seed, r in _seed_records(table, t, row, col).items()}

    c = _contrast(axis, col_a, by_seed(row_a, col_a), by_seed(row_b, col_b))
    cells = [_interval_text(*est) if (est := c.pooled(task)) else "-" for task in axis.tasks]
    over = c.over_tasks()
    return cells, _interval_text(*over) if over else "-"


def _mean_row(axis: Axis, table, row: str, columns: list[str]) -> list[str]:
    """Each column's mean over the tasks, on the seeds that every column done at all the tasks has at each task,
    so that the row's entries compare (a column run on one good seed is not set beside the default's three);
    - for a column not done at every task, or where no seed is common to the columns at a task."""
    def seeds(task: str, col: str) -> dict[int, float]:
        return {seed: r["final_success_rate"] for seed, r in _seed_records(table, task, row, col).items()}

    shown = [c for c in columns if all(seeds(t, c) for t in axis.tasks)]
    common = {t: set.intersection(*(set(seeds(t, c)) for c in shown)) if shown else set() for t in axis.tasks}
    if not all(common.values()):
        return ["-"] * len(columns)
    return [f"{np.mean([np.mean([seeds(t, c)[s] for s in common[t]]) for t in axis.tasks]):.2f}"
            if c in shown else "-" for c in columns]


def axis_section(axis: Axis, records: dict[str, dict[str, Any]], img_dir: Path) -> list[str]:
    records, stand_ins = as_evaluated(axis, records)
    table = axis_records(axis, records)
    columns, rows = _columns(axis), axis.rows
    n_cells = len(axis.cells())
    done = sum(len(v) for v in table.values())
    seeds = "/".join(map(str, axis.seeds))
    lines = [f"## {axis.title} (`ablate-{axis.name}`)", "", axis.question, "",
             f"Cells done: {done} of {n_cells} ({len(axis.tasks)} tasks x {len(axis.variants)} variants x seeds "
             f"{seeds}). Final success, mean ± std over seeds (n); the mean row takes, at each task, the seeds "
             f"that all its columns have. The default is **{axis.default}**."
             + (f" The paper: {axis.paper}." if axis.paper else " The paper has no such table."), ""]
    first = ["task", *(["method"] if len(rows) > 1 else [])]
    lines += [table_row([*first, *columns]), "|---" * (len(first) + len(columns)) + "|"]
    for row in rows:
        for task in axis.tasks:
            entries = [fmt_seeds(_rates(table.get((task, row, col), []))) for col in columns]
            lines.append(table_row([task, *([row] if len(rows) > 1 else []), *entries]))
        means = _mean_row(axis, table, row, columns)
        lines.append(table_row([f"mean of the {len(axis.tasks)} tasks", *([row] if len(rows) > 1 else []), *means]))
    paper = paper_ablations().get(axis.base)
    if paper:
        lines += ["", f"The paper's numbers ({paper['table']}; its tasks and budget, 3000 epochs):", "",
                  table_row(["paper task", *columns]), "|---" * (1 + len(columns)) + "|"]
        for task, values in paper["tasks"].items():
            lines.append(table_row([task, *(f"{values[c]:.2f}" if c in values else "-" for c in columns)]))
    lines += ["", *stand_ins, TEXT["differences"].format(default=axis.default), "",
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


def _numeric(columns: list[str]) -> list[float | None]:
    """Each column's value where it is a number (alpha, demonstrations, sampling steps), else None (a reference
    column such as DP3's)."""
    out: list[float | None] = []
    for c in columns:
        try:
            out.append(float(c))
        except ValueError:
            out.append(None)
    return out


def _plot(axis: Axis, table, png: Path) -> None:
    """A numeric axis of three or more values (alpha, demonstrations, sampling steps): success against the value,
    a line per task (and row); otherwise bars per column (mean over seeds), a circle per seed, grouped by task."""
    columns, rows = _columns(axis), axis.rows
    values = _numeric(columns)
    if sum(v is not None for v in values) >= 3:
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
        ax.set_title(f"ablate-{axis.name}: final success, mean over seeds (bars) and each seed (circles);\n"
                     "the default outlined", fontsize=10, pad=30)


def _plot_lines(axis: Axis, table, png: Path, values: list[float | None]) -> None:
    """Success against the numeric columns, a line per task (and row); a reference column (DP3's) is a dashed
    horizontal line per task at its mean over seeds."""
    columns, rows = _columns(axis), axis.rows
    numeric = [(x, c) for x, c in zip(values, columns) if x is not None]
    xs_all = [x for x, _ in numeric]
    styles = ["-", "--", ":", "-."]
    with figure(png, (7, 4.2)) as (fig, ax):
        for i, row in enumerate(rows):
            for j, task in enumerate(axis.tasks):
                pts = [(x, np.mean(v)) for x, col in numeric if (v := _rates(table.get((task, row, col), [])))]
                if pts:
                    ax.plot(*zip(*pts), styles[i % len(styles)], marker="o", ms=4, color=f"C{j}",
                            label=f"{task}" + (f" ({row})" if row else ""))
                for col in (c for x, c in zip(values, columns) if x is None):
                    if v := _rates(table.get((task, row, col), [])):
                        ax.axhline(np.mean(v), color=f"C{j}", lw=1.0, ls="--", alpha=0.7,
                                   label=f"{task}: {col}")
        ax.set_xscale("log" if min(xs_all) > 0 else "symlog", **({} if min(xs_all) > 0 else {"linthresh": 0.5}))
        ax.minorticks_off()  # a log axis would label its minor ticks between the columns ("6 x 10^0")
        ax.set_xticks(xs_all)
        ax.set_xticklabels([c for _, c in numeric])
        ax.axvline(values[columns.index(axis.default)], color="grey", lw=0.8, ls=":")
        ax.set_xlabel(axis.title.split(" (")[0])
        ax.set_ylabel("final success rate (mean over seeds)")
        ax.set_ylim(0, 1.05)
        ax.legend(fontsize=7, ncol=2, frameon=False, handlelength=3.5)  # long enough to show a row's dashes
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


@dataclass(frozen=True)
class Float32Pairs:
    """One method's unswept cells here (fast path) against the same cells of cpu8 (float32)."""

    pairs: int
    mean: float  # fast minus float32, final success
    half: float | None  # of the 95% t interval; None with one pair
    fast_mean: float
    float32_mean: float

    @property
    def excludes_zero(self) -> bool:
        return self.half is not None and abs(self.mean) > self.half


def float32_pairs(suite: Suite, records: list[dict[str, Any]], reference: list[dict[str, Any]]
                  ) -> dict[str, Float32Pairs]:
    """Per method, the mean paired difference in final success of the fast-path cells and cpu8's float32 ones."""
    from scipy import stats

    ref = {(r["task"], r["method"], r["seed"]): r for r in reference if not r.get("sweep")}
    out = {}
    for method in suite.methods:
        pairs = [(r, ref[k]) for r in records if not r["sweep"] and r["method"] == method
                 and (k := (r["task"], r["method"], r["seed"])) in ref]
        if not pairs:
            continue
        diffs = [a["final_success_rate"] - b["final_success_rate"] for a, b in pairs]
        half = (float(stats.t.ppf(0.975, len(diffs) - 1) * np.std(diffs, ddof=1) / len(diffs) ** 0.5)
                if len(diffs) > 1 else None)
        out[method] = Float32Pairs(len(pairs), float(np.mean(diffs)), half,
                                   float(np.mean([a["final_success_rate"] for a, _ in pairs])),
                                   float(np.mean([b["final_success_rate"] for _, b in pairs])))
    return out


def _f32_interval(p: Float32Pairs) -> str:
    if p.half is None:
        return "-"
    text = f"[{p.mean - p.half:+.3f}, {p.mean + p.half:+.3f}]"
    return f"**{text}**" if p.excludes_zero else text


def against_float32(pairs: dict[str, Float32Pairs]) -> list[str]:
    """The section comparing the unswept cells here (fast path) with the same cells of cpu8 (float32)."""
    if not pairs:
        return []
    lines = ["## The default cells against cpu8's float32 cells", "", TEXT["float32"], "",
             table_row(["method", "pairs", "mean fast - float32", "95% interval", "fast mean", "float32 mean"]),
             "|---|---|---|---|---|---|"]
    for method, p in pairs.items():
        lines.append(table_row([method, str(p.pairs), f"{p.mean:+.3f}", _f32_interval(p), f"{p.fast_mean:.2f}",
                                f"{p.float32_mean:.2f}"]))
    return lines + [""]


@dataclass(frozen=True)
class Contrast:
    """Cells of one column against cells of another, paired by task and seed."""

    axis: str
    name: str
    tasks: tuple[str, ...]
    pairs: dict[str, list[tuple[dict, dict]]]  # task -> (this cell's record, the other's), one per seed both have

    @property
    def n_pairs(self) -> int:
        return sum(len(v) for v in self.pairs.values())

    def pooled(self, task: str | None = None) -> tuple[float, float, float] | None:
        """The difference with the episodes of every pair (of one task's, if named) pooled (Newcombe); None without
        a pair."""
        pairs = [p for t, v in self.pairs.items() if task in (None, t) for p in v]
        ours, theirs = [a for a, _ in pairs], [b for _, b in pairs]
        return difference_interval(*pooled_successes(ours), *pooled_successes(theirs)) if ours else None

    def over_tasks(self) -> tuple[float, float, float] | None:
        """The mean over the tasks with the seed spread (Welch); None unless every task has 2 pairs or more."""
        if any(len(self.pairs.get(t, [])) < 2 for t in self.tasks):
            return None
        return seed_spread_difference({t: _rates([a for a, _ in self.pairs[t]]) for t in self.tasks},
                                      {t: _rates([b for _, b in self.pairs[t]]) for t in self.tasks})


def _variant_records(axis: Axis, v: Variant, records: dict[str, dict[str, Any]]) -> dict[tuple[str, int], dict]:
    out = {}
    for task in axis.tasks:
        for seed in axis.seeds:
            rec = records.get(Cell(task, v.method, seed, v.sweep, v.label).id)
            if rec is not None and rec.get("final_success_rate") is not None:
                out[(task, seed)] = rec
    return out


def _contrast(axis: Axis, name: str, a: dict[tuple[str, int], dict], b: dict[tuple[str, int], dict]) -> Contrast:
    pairs: dict[str, list[tuple[dict, dict]]] = defaultdict(list)
    for key in sorted(set(a) & set(b)):
        pairs[key[0]].append((a[key], b[key]))
    return Contrast(axis.name, name, axis.tasks, dict(pairs))


def against_defaults(axes: list[Axis], records: dict[str, dict[str, Any]]) -> list[Contrast]:
    """Every variant against its axis's default in the same row, but a plain DP3 reference column (the contrasts
    with DP3 are ``against_dp3``'s)."""
    out = []
    for axis in axes:
        evaluated, _ = as_evaluated(axis, records)
        default = {v.row: v for v in axis.variants if v.column == axis.default}
        for v in axis.variants:
            if v.column != axis.default and not (v.method == "DP3" and not v.row):
                name = f"{v.row} {v.column}" if v.row else v.column
                out.append(_contrast(axis, name, _variant_records(axis, v, evaluated),
                                     _variant_records(axis, default[v.row], evaluated)))
    return out


def against_dp3(axes: list[Axis], records: dict[str, dict[str, Any]]) -> list[Contrast]:
    """BridgePolicy at every setting of the axes against DP3 on the same tasks, seeds and demonstrations: the DP3
    column of an axis that has a DP3 row (demonstrations, points, sampling steps), plain DP3 otherwise. A setting
    that two axes share on the same tasks counts once."""
    out, seen = [], set()
    for axis in axes:
        evaluated, _ = as_evaluated(axis, records)
        dp3_row = {v.column: v for v in axis.variants if v.method == "DP3" and v.row == "DP3"}
        for v in axis.variants:
            key = (axis.tasks, axis.seeds, v.sweep, v.label)
            if v.method != "BridgePolicy" or key in seen:
                continue
            seen.add(key)
            partner = dp3_row.get(v.column, Variant("DP3", method="DP3"))
            name = "default" if v.column == axis.default else v.column
            out.append(_contrast(axis, name, _variant_records(axis, v, evaluated),
                                 _variant_records(axis, partner, evaluated)))
    return out


def _contrast_table(contrasts: list[Contrast]) -> list[str]:
    """A row per contrast that has a pair; one line naming those that have none yet."""
    lines = [table_row(["axis", "setting", "pairs (tasks)", "episodes pooled", "over the tasks, with the seed "
                        "spread"]), "|---|---|---|---|---|"]
    waiting = defaultdict(list)
    for c in contrasts:
        pooled, over = c.pooled(), c.over_tasks()
        if pooled is None:
            waiting[c.axis].append(c.name)
            continue
        lines.append(table_row([c.axis, c.name, f"{c.n_pairs} ({len(c.pairs)} of {len(c.tasks)})",
                                _interval_text(*pooled), _interval_text(*over) if over else "-"]))
    if len(lines) == 2:
        lines = []
    if waiting:
        lines += ["", "No pair yet: " + "; ".join(f"{axis} ({', '.join(names)})" for axis, names in waiting.items())
                  + "."]
    return lines


def _excluding(contrasts: list[Contrast], how: str) -> tuple[list[Contrast], list[tuple[Contrast, tuple]]]:
    """(the contrasts that can be read this way, those of them whose interval excludes 0 with their estimate)."""
    able = [(c, est) for c in contrasts if (est := getattr(c, how)()) is not None]
    return [c for c, _ in able], [(c, est) for c, est in able if est[1] > 0 or est[2] < 0]


def _names(found: list[tuple[Contrast, tuple]]) -> str:
    return "; ".join(f"{c.axis} {c.name} {_interval_text(*est).strip('*')}" for c, est in found)


def _findings(contrasts: list[Contrast], against: str) -> list[str]:
    """Two sentences: what the seed-spread intervals say and what the pooled ones say."""
    out = []
    able, found = _excluding(contrasts, "over_tasks")
    if not able:
        out.append(f"No setting has 2 seeds on every task of its axis yet, so none can be read against {against} "
                   "with the seed spread.")
    else:
        out.append(f"With the seed spread, {len(found)} of the {len(able)} settings that have 2 seeds on every task "
                   f"differ from {against} outside the interval" + (f": {_names(found)}." if found else "."))
    able, found = _excluding(contrasts, "pooled")
    largest = sorted(((c, c.pooled()) for c in able), key=lambda ce: -abs(ce[1][0]))[:3]
    if able:
        out.append(f"With the episodes pooled (narrower than it should be: it leaves the seeds' spread out), "
                   f"{len(found)} of {len(able)} differ outside the interval" + (f": {_names(found)}" if found else "")
                   + f"; the largest differences are {_names(largest)}.")
    return out


def _fast_path_lean(f32: dict[str, Float32Pairs]) -> str:
    """What the float32 check says of the BridgePolicy-DP3 contrasts made on the fast path."""
    def said(method: str) -> str:
        p = f32[method]
        return f"{method}'s {p.mean:+.3f} {_f32_interval(p).strip('*')} over {p.pairs} pairs"

    dp3, bp = f32["DP3"], f32.get("BridgePolicy")
    text = ("Fast path minus float32 on the same cells (the section above): " + said("DP3")
            + (f", {said('BridgePolicy')}" if bp else "") + ". ")
    if not dp3.excludes_zero or (bp is not None and bp.excludes_zero):
        return text + "That check does not show the fast path favouring either method."
    return text + (f"The fast path costs DP3 success and is not shown to cost BridgePolicy any, so a BridgePolicy "
                   f"lead over DP3 here overstates the float32 one (by about {-dp3.mean:.2f} if the shift holds)."
                   if dp3.mean < 0 else "The fast path lifts DP3, so a BridgePolicy lead here understates the "
                   "float32 one.")


# axis -> (why its default is suspect, how its contrasts are introduced)
SUSPECTS = {
    "aligner": ("the freeze point, 33 of 2000 steps, inside the warmup", "Against freezing at 33 steps"),
    "loss-adroit": ("the L1 loss on Adroit, which gave up the arm's 4 action channels for the hand's 24 on the "
                    "door and the hammer in the swept cells of [adroit.md](adroit.md), and which L2 has replaced there",
                    "Against L2, Adroit's default now"),
}


def _paragraphs(sentences: list[str]) -> list[str]:
    return [x for s in sentences for x in (s, "")]


def reading(axes: list[Axis], records: dict[str, dict[str, Any]], f32: dict[str, Float32Pairs],
            done: int, total: int) -> list[str]:
    """The page's last section: which settings move BridgePolicy's success, whether any puts it ahead of DP3, and
    whether a default is an artefact of the small budget, each as the intervals of the result files say."""
    defaults, dp3 = against_defaults(axes, records), against_dp3(axes, records)
    trained = [c for c in defaults if c.axis != "nfe"]
    lines = ["## The reading", "",
             ("Every axis is complete." if done == total else
              f"Provisional: {done} of {total} cells are in, so most intervals below are wide or absent; this "
              "section is generated from the result files and changes as cells land."), "",
             "**Which parts move BridgePolicy's success.** Each setting against its axis's default, paired by task "
             "and seed (Newcombe's interval with the episodes pooled; over the tasks, Welch's with the seeds' "
             "spread, once every task has 2 seeds). **Bold**: the interval excludes 0.", "",
             *_contrast_table(defaults), "", *_paragraphs(_findings(trained, "the default"))]
    lines += ["**Whether a setting puts BridgePolicy ahead of DP3.** BridgePolicy at each setting minus DP3 on the "
              "same tasks, seeds and demonstrations (plain DP3 where the axis has no DP3 row; a task without DP3 "
              "cells in this suite is left out).", "", *_contrast_table(dp3), "", *_paragraphs(_findings(dp3, "DP3"))]
    if "DP3" in f32:
        lines += _paragraphs([_fast_path_lean(f32)])
    lines += ["**Whether a default is an artefact of the small budget.** The suspects: "
              + "; ".join(f"{why} (`ablate-{axis}`)" for axis, (why, _) in SUSPECTS.items()) + ".", ""]
    for axis, (_, against) in SUSPECTS.items():
        found = [c for c in trained if c.axis == axis and c.pooled()]
        if not found:
            lines += [f"{against}: no pair yet.", ""]
        else:
            lines += [f"{against}: " + "; ".join(
                f"{c.name} {_interval_text(*c.pooled()).strip('*')} pooled ({c.n_pairs} pairs)"
                + (f", {_interval_text(*c.over_tasks()).strip('*')} with the seed spread" if c.over_tasks() else "")
                for c in found) + ".", ""]
    _, excluding = _excluding(trained, "over_tasks")
    better = [(c, est) for c, est in excluding if est[1] > 0]  # a setting worse than its default changes nothing
    lines.append("A default changes only where a setting beats it with an interval (with the seed spread) above 0; "
                 + ("none beats the defaults the tables have now." if not better
                    else f"these do: {_names(better)}. Every cell on this page ran on the defaults its tables name."))
    changed = [a for a in axes if a.changed]
    if changed:
        lines += ["", "Changed so far: " + "; ".join(f"`ablate-{a.name}`'s default, {a.default}, was {a.changed}"
                                                      for a in changed) + "."]
    return lines + [""]


def load_ablation_records(results_dirs: list[Path]) -> dict[str, dict[str, Any]]:
    """cell id -> record over the folders (the first folder wins)."""
    seen: dict[str, dict[str, Any]] = {}
    for d in results_dirs:
        for r in load_results(d):
            seen.setdefault(r["cell"], r)
    return seen


def shared_datasets(records: list[dict[str, Any]], plan: dict[str, Cell]) -> dict[str, str]:
    """Each task's fingerprint of the demonstrations its variants share, from the records of ``plan``'s cells: not
    those of a variant whose sweep chooses its own (``bench.is_data_key``: more or fewer episodes or points, or
    another environment, such as the goal marker shown). Shared cells of one task on different sets are an error
    (``dataset_fingerprints``)."""
    return dataset_fingerprints([r for r in records
                                 if not any(is_data_key(key) for key, _ in plan[r["cell"]].sweep)])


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
    fingerprints = shared_datasets(mine, plan)
    trained = [r for r in mine if not r.get("evaluates")]
    lines = [
        "# Ablations: which part of BridgePolicy carries its gain", "",
        suite.description, "",
        f"Cells done: {len(mine)} of {len(known)} ({len(trained)} trained, {len(mine) - len(trained)} "
        "evaluation-only). Made by `bridgepolicy bench --suite ablations` (one axis: `--suite ablate-NAME`) and "
        "`bridgepolicy bench-report --suite ablations`; a table with cells missing says how many it holds.", "",
        "## Protocol", "",
        f"- demonstrations: {suite.episodes} expert episodes per task (seeds from 0), {suite.n_points} points, "
        "shared by every variant and seed but where the axis varies them (demonstrations, points, the goal "
        "marker);",
        *(["- demonstration fingerprints of those sets: " + ", ".join(f"{t} `{fp}`" for t, fp in fingerprints.items())
           + ";"] if fingerprints else []),
        f"- training: preset `{suite.preset}` with {json.dumps(suite.train)}: the same for every variant; a "
        "variant changes only what its column names;",
        f"- evaluation: {episodes}; **final** success (the last checkpoint) throughout;",
        *_borrowed(suite, mine, plan),
        *compute_cost(suite, trained),
        "- the paper's numbers are on its own tasks (Adroit, DexArt and other MetaWorld tasks) at 3000 epochs, its "
        "Adroit rows from demonstrations of its own experts (ours: [adroit.md](adroit.md)); they are given beside "
        "ours for the direction of each effect, not as a target for these cells;",
        "- the Adroit twins of four axes (`ablate-*-adroit`) have tables of their own, so that no mean mixes the two "
        "benchmarks; their cells run after the MetaWorld cells of their group.",
        "",
    ]
    img_dir = out_md.parent / "img"
    for axis in axes:
        lines += axis_section(axis, records, img_dir)
    float32 = [d.parent / "cpu8" for d in results_dirs if (d.parent / "cpu8").is_dir()]
    f32 = float32_pairs(suite, mine, [r for d in float32[:1] for r in load_results(d)]) if float32 else {}
    lines += against_float32(f32)
    lines += reading(axes, records, f32, len(mine), len(known))
    return write_page(out_md, lines)
