"""Turn benchmark result files into docs/results.md and a plot, in the layout of the paper's tables."""

from __future__ import annotations

import functools
import json
import math
from collections import defaultdict
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from bridgepolicy.bench import CellCosts, Suite, load_results
from bridgepolicy.bench import cells as suite_cells
from bridgepolicy.envs import registry
from bridgepolicy.envs.tasks import DIFFICULTY
from bridgepolicy.viz import figure

GROUP_TITLES = {"easy": "Easy", "medium": "Medium", "hard": "Hard", "very_hard": "Very Hard", "adroit": "Adroit"}
GROUPS = (*DIFFICULTY, "adroit")  # the order of the paper's Table 1 (registry.task_group names them)
GROUP_HEADINGS = {**{lv: f"MetaWorld {GROUP_TITLES[lv]}" for lv in DIFFICULTY}, "adroit": "Adroit"}

# The page's fixed text, in the order the page reads; the functions below add the numbers.
TEXT = {
    "protocol_tail": [
        "- entries are mean ± std over seeds; the paper's numbers (3000 epochs, GPU scale) stand beside ours.",
    ],
    "summary": (
        "Ours: per seed, the mean over the group's tasks in this suite, then mean ± std over the seeds that have "
        "every task of the group done (n). \"paper, these tasks\": the paper's per-task numbers averaged over the "
        "same tasks. \"paper Table 1\": the paper's mean over every task of the group, for context."
    ),
    "per_seed": (
        "Each entry gives a cell's evaluations in the order of training (the last is **final**), the seeds side by "
        "side; - is a cell not done yet."
    ),
    "pooled": (
        "Each entry is the difference of the pooled success rates with its 95% interval (Newcombe's score method); "
        "**bold** where the interval excludes 0. Pooling treats the seeds' episodes as one sample, so the interval "
        "leaves out the spread between training seeds."
    ),
    "over_tasks": (
        "Each entry is the mean over the tasks of the difference of the mean success over seeds, with a 95% interval "
        "from the per-seed rates (Welch's t, Satterthwaite's degrees of freedom), so it counts the spread between "
        "training seeds as well as the episodes' noise; **bold** where it excludes 0; - until every task of the "
        "column has at least 2 seeds for both methods. With 3 seeds a task, these intervals are wide: the spread "
        "between seeds is itself estimated from 3 numbers. Intervals are cut to [-1, +1], the range of a "
        "difference of success rates."
    ),
    "curve_lr": (
        "The learning rate follows one cosine schedule over the whole run, so the success at step 1000 here is not "
        "that of a 1000-step run."
    ),
}


def section(title: str, intro: str, columns: list[str]) -> list[str]:
    """A section's heading, its fixed text and the head of its table."""
    return [f"## {title}", "", intro, "", table_row(columns), "|---" * len(columns) + "|"]


def table_row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


@functools.cache
def _paper() -> dict[str, Any]:
    return json.loads(resources.files("bridgepolicy.data").joinpath("paper_results.json").read_text())


def paper_results() -> dict[str, dict[str, list[float]]]:
    """task -> method -> [mean, std] from the paper's appendix tables."""
    return _paper()["tasks"]


def paper_ablations() -> dict[str, dict[str, Any]]:
    """axis -> {"table": where in the paper, "tasks": paper task -> column -> success} (bridgepolicy.ablations)."""
    return _paper()["ablations"]


def paper_table1() -> dict[str, dict[str, list[float]]]:
    """method -> group (MetaWorld's difficulty levels, "adroit") -> [mean, std] from the paper's Table 1 (every
    task of the group)."""
    return _paper()["table1"]["groups"]


def _table(records: list[dict], metric: str) -> dict[str, dict[str, list[float]]]:
    """method -> task -> values over seeds."""
    t: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if r.get(metric) is not None:
            t[r["method"]][r["task"]].append(r[metric])
    return t


def fmt_seeds(values: list[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.2f} (n=1)"
    return f"{np.mean(values):.2f}±{np.std(values):.2f} (n={len(values)})"


def merged_results(suite: Suite, results_dirs: list[Path]) -> list[dict[str, Any]]:
    """The records of the suite's cells (not of a sweep beside them, ``bench --sweep``) from several folders, e.g.
    one per machine; a cell found in more than one folder counts once (the first folder wins)."""
    ids = {c.id for c in suite_cells(suite)}
    seen: dict[str, dict[str, Any]] = {}
    for d in results_dirs:
        for r in load_results(d):
            if r["suite"] == suite.name and r["cell"] in ids:
                seen.setdefault(r["cell"], r)
    return list(seen.values())


def default_report_path(suite: Suite) -> Path:
    """docs/results.md for cpu8, docs/results-X.md for another table (suite X), docs/ablations.md for any
    ablation suite; for a curve,
    docs/learning-curve.md (suite `curve`) or docs/learning-curve-X.md (suite `curve-X`)."""
    if suite.kind == "ablation":
        return Path("docs/ablations.md")
    if suite.kind != "curve":
        return Path("docs/results.md" if suite.name == "cpu8" else f"docs/results-{suite.name}.md")
    tag = suite.name.removeprefix("curve").lstrip("-")
    return Path(f"docs/learning-curve-{tag}.md" if tag else "docs/learning-curve.md")


READING = "## Reading"  # a hand-written section from this heading on survives regeneration


def evaluation_words(suite: Suite) -> tuple[int, str]:
    """Episodes per evaluation and the words for its seeds, as the suite's cells are configured."""
    from bridgepolicy.train import preset

    ev = preset(suite.preset, **suite.train).eval
    return ev.episodes, f"{ev.episodes} episodes, seeds {ev.seed}-{ev.seed + ev.episodes - 1}"


def write_page(out_md: Path, lines: list[str]) -> Path:
    """Write the generated report, keeping a hand-written "## Reading ..." section of the old one."""
    text = "\n".join(lines) + "\n"
    old = out_md.read_text() if out_md.is_file() else ""
    if READING in old:
        text += "\n" + old[old.index(READING):].rstrip() + "\n"
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text(text)
    return out_md


def dataset_fingerprints(records: list[dict[str, Any]]) -> dict[str, str]:
    """Each task's demonstration fingerprint, from the records that carry one. Cells of one task
    trained on different demonstrations (a machine that collected with other versions, say) are not
    comparable, so that is an error naming them."""
    seen: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        fp = r.get("dataset", {}).get("sha256")
        if fp:
            seen[r["task"]][fp].append(r["cell"])
    for task, by_fp in seen.items():
        if len(by_fp) > 1:
            parts = "; ".join(f"{fp}: {', '.join(sorted(c))}" for fp, c in sorted(by_fp.items()))
            raise ValueError(f"the {task} cells were trained on different demonstrations ({parts}); "
                             "re-run the cells of one side on the other's dataset")
    return {task: next(iter(by_fp)) for task, by_fp in sorted(seen.items())}


PRECISION_WORDS = {"fp32": "float32", "bf16": "bf16 autocast", "bf16-encoders": "bf16 autocast but for the U-Net",
                   "bf16-encoders, fp32": "mixed paths: float32 and bf16 autocast but for the U-Net"}


def compute_cost(suite: Suite, records: list[dict[str, Any]]) -> list[str]:
    """The protocol's line on what the cells cost (``bench.CellCosts``)."""
    cost = CellCosts.of(records)
    if cost.median_cell_seconds is None:
        return []
    per_step = ", ".join(f"{m} {cost.median_step_seconds[m]:.2f}" for m in suite.methods if m in cost.median_step_seconds)
    evals = cost.median_final_eval_seconds
    return [
        f"- compute ({'/'.join(cost.cpus)} CPUs, {PRECISION_WORDS.get(', '.join(cost.precisions), ', '.join(cost.precisions))}"
        f"{f', {cost.cells_at_once} cells at a time' if cost.cells_at_once > 1 else ''}): a median cell took "
        f"{cost.median_cell_seconds / 60:.1f} min ({cost.whole_cells} cells that ran in one go); median seconds per "
        f"training step {per_step}"
        + (f"; the final evaluation a median {evals:.0f} s" if evals else "")
        + f"; the {cost.cells} cells done took {cost.total_seconds / 3600:.1f} h in all"
        + (f" (CPU: {_cpu_words(cost.cpu_models)}; seconds differ between CPUs)" if any(cost.cpu_models) else "") + ";",
    ]


def _cpu_words(models: dict[str, int]) -> str:
    """Cells per CPU, in words: "AMD EPYC (AVX2, no bf16 units) 4 cells, unnamed 95 (older files)"."""
    return ", ".join(f"{cpu} {n} cell{'s' * (n != 1)}" if cpu else f"unnamed {n} (files made before they named it)"
                     for cpu, n in models.items())


def _header(suite: Suite, records: list[dict[str, Any]], title: str, detail: str = "", after: str = ""
            ) -> list[str]:
    """The title, the suite's description, and how many of its cells the page is made of (``detail`` after
    the count, ``after`` after the sentence)."""
    n_cells = len(suite.tasks) * len(suite.methods) * len(suite.seeds)
    return [f"# {title}: suite `{suite.name}`", "", suite.description, "",
            f"Cells done: {len(records)} of {n_cells}{detail}. Made by `bridgepolicy bench --suite {suite.name}` and "
            f"`bridgepolicy bench-report --suite {suite.name}`." + (f" {after}" if after else "")]


def write_report(suite: Suite, results_dirs: list[Path] | Path, out_md: Path) -> Path:
    """The suite's page, section by section as it reads, from the result files of ``results_dirs``."""
    if isinstance(results_dirs, (str, Path)):
        results_dirs = [Path(results_dirs)]
    if suite.kind == "ablation":
        from bridgepolicy.ablation_report import write_ablation_report  # it builds on this module

        return write_ablation_report(suite, results_dirs, out_md)
    records = merged_results(suite, results_dirs)
    if suite.kind == "curve":
        return _write_curve(suite, records, out_md)
    final = _table(records, "final_success_rate")
    groups: dict[str, list[str]] = defaultdict(list)
    for task in suite.tasks:
        groups[registry.task_group(task)].append(task)
    lines = [
        *_header(suite, records, "Benchmark results",
                 f" ({len(suite.tasks)} tasks x {len(suite.methods)} methods x {len(suite.seeds)} seeds)"),
        "",
        *_protocol(suite, records),
        *_group_tables(suite, records, groups),
        *_summary(suite, records, groups),
        *_per_seed(suite, records),
        *_against_baselines(suite, records),
        *_over_tasks(suite, final, groups),
        *_verdicts(suite, final),
    ]
    png = out_md.parent / "img" / f"results_{suite.name}.png"
    if records:
        _plot(suite, final, png)
        lines += [f"![success per method and task](img/{png.name})", ""]
    return write_page(out_md, lines)


def _protocol(suite: Suite, records: list[dict[str, Any]]) -> list[str]:
    """What every cell was given: data, training, evaluation, and what the cells cost."""
    _, episodes = evaluation_words(suite)
    fingerprints = dataset_fingerprints(records)
    return [
        "## Protocol",
        "",
        f"- demonstrations: {suite.episodes} successful expert episodes per task (seeds from 0), "
        f"{suite.n_points} points, shared by every method and seed;",
        *(["- demonstration fingerprints (`Demonstrations.fingerprint()`, the same in every cell that records "
           "one): " + ", ".join(f"{t} `{fp}`" for t, fp in fingerprints.items()) + ";"] if fingerprints else []),
        f"- training: preset `{suite.preset}` with {json.dumps(suite.train)}; every method gets the same data, "
        "encoder, U-Net preset (Simple DP3 excepted), batch and steps;",
        *(["- DP reads the RGB images of the same episodes (84 x 84, collected with them from the same seeds: "
           "its datasets' clouds, states and actions have the fingerprints above) through its ResNet-18 in place "
           "of the point-cloud encoder, and VITA has its own networks in place of the U-Net, scaled with the "
           "preset ([heads.md](heads.md));"] if {"DP", "VITA"} & set(suite.methods) else []),
        f"- evaluation: {episodes}; **final** is the last checkpoint's success, "
        "**best** the mean of the best (up to 5) evaluations during training (the paper's best-5; optimistic);",
        *([f"- tuned on these tasks: {suite.tuning};"] if suite.tuning else []),
        *compute_cost(suite, records),
        *TEXT["protocol_tail"],
        *([f"- {suite.budget_note}."] if suite.budget_note else []),
        "",
    ]


def _group_tables(suite: Suite, records: list[dict[str, Any]], groups: dict[str, list[str]]) -> list[str]:
    """One table per difficulty group, in the paper's appendix layout: final, best and the paper's row."""
    paper = paper_results()
    final, best = _table(records, "final_success_rate"), _table(records, "best5_success_rate")
    lines = []
    for level in GROUPS:
        tasks = groups.get(level)
        if not tasks:
            continue
        lines += [f"## {GROUP_HEADINGS[level]}", "", table_row(["method", *tasks, "group mean"]),
                  "|---" * (len(tasks) + 2) + "|"]
        for method in suite.methods:
            for label, table in (("final", final), ("best", best)):
                means = [np.mean(table[method][t]) for t in tasks if table[method][t]]
                group = f"{np.mean(means):.2f}" if len(means) == len(tasks) else "-"
                lines.append(table_row([f"{method} ({label})", *(fmt_seeds(table[method][t]) for t in tasks), group]))
            ref = [paper.get(t, {}).get(method) for t in tasks]
            if any(ref):
                group = f"{np.mean([v[0] for v in ref]):.2f}" if all(ref) else "-"
                lines.append(table_row([f"{method} (paper)", *(f"{v[0]:.2f}±{v[1]:.2f}" if v else "-" for v in ref), group]))
        lines.append("")
    return lines


def _per_seed(suite: Suite, records: list[dict[str, Any]]) -> list[str]:
    """Every cell's success at each evaluation step, seeds side by side: how a head got to its final number."""
    by_cell = {(r["task"], r["method"], r["seed"]): curve_points(r) for r in records}
    steps = sorted({s for pts in by_cell.values() for s, _ in pts})
    if not steps:
        return []
    seeds = " / ".join(f"seed {s}" for s in suite.seeds)
    lines = section(f"Every cell, step by step (success at steps {', '.join(map(str, steps))}; {seeds})",
                     TEXT["per_seed"], ["task", *suite.methods])
    for task in suite.tasks:
        row = []
        for method in suite.methods:
            per_seed = [by_cell.get((task, method, seed)) for seed in suite.seeds]
            row.append(" / ".join(" -> ".join(f"{v:.2f}" for _, v in pts) if pts else "-" for pts in per_seed))
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    return lines + [""]


def _group_means_per_seed(records: list[dict], metric: str, method: str, tasks: list[str]) -> list[float]:
    """For each seed that has every task of `tasks` done: the mean of `metric` over those tasks."""
    by_seed: dict[int, dict[str, float]] = defaultdict(dict)
    for r in records:
        if r["method"] == method and r["task"] in tasks and r.get(metric) is not None:
            by_seed[r["seed"]][r["task"]] = r[metric]
    return [float(np.mean(list(v.values()))) for v in by_seed.values() if len(v) == len(tasks)]


def _summary(suite: Suite, records: list[dict], groups: dict[str, list[str]]) -> list[str]:
    """The group means in the layout of the paper's Table 1: ours over this suite's tasks, the paper's
    per-task numbers averaged over the same tasks, and Table 1 itself (every task of each group)."""
    levels = [lv for lv in GROUPS if groups.get(lv)]
    table1 = paper_table1()
    paper = paper_results()
    lines = section("Summary: group means (the layout of the paper's Table 1)", TEXT["summary"],
                     ["method", *(GROUP_TITLES[lv] for lv in levels), "mean of groups"])
    for method in suite.methods:
        for label, metric in (("final", "final_success_rate"), ("best", "best5_success_rate")):
            per_group = [_group_means_per_seed(records, metric, method, groups[lv]) for lv in levels]
            cells = [fmt_seeds(v) for v in per_group]
            mean = f"{np.mean([np.mean(v) for v in per_group]):.2f}" if all(per_group) else "-"
            lines.append(f"| {method} ({label}) | " + " | ".join(cells) + f" | {mean} |")
        ref = [[paper.get(t, {}).get(method) for t in groups[lv]] for lv in levels]
        if all(all(r) for r in ref):
            means = [float(np.mean([v[0] for v in r])) for r in ref]
            lines.append(f"| {method} (paper, these tasks) | " + " | ".join(f"{m:.2f}" for m in means)
                         + f" | {np.mean(means):.2f} |")
        if method in table1 and all(lv in table1[method] for lv in levels):
            vals = [table1[method][lv] for lv in levels]
            lines.append(f"| {method} (paper Table 1) | " + " | ".join(f"{v[0]:.2f}±{v[1]:.2f}" for v in vals)
                         + f" | {np.mean([v[0] for v in vals]):.2f} |")
    return lines + [""]


def pooled_successes(records: list[dict]) -> tuple[int, int]:
    """(successes, episodes) of the records' final evaluations, summed (over seeds, say)."""
    k = n = 0
    for r in records:
        if r.get("final_success_rate") is not None:
            episodes = int(r["config"]["eval"]["episodes"])
            k += int(round(r["final_success_rate"] * episodes))
            n += episodes
    return k, n


def _pooled(records: list[dict], method: str, task: str) -> tuple[int, int]:
    """(successes, episodes) of the final evaluations of a method on a task, summed over seeds."""
    return pooled_successes([r for r in records if r["method"] == method and r["task"] == task])


def difference_interval(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float, float]:
    """p1 - p2 and its 95% interval by Newcombe's hybrid score method (built on the two Wilson intervals;
    sound near 0 and 1, unlike the normal approximation)."""
    from bridgepolicy.evaluate import wilson_interval

    p1, p2 = k1 / n1, k2 / n2
    (l1, u1), (l2, u2) = wilson_interval(k1, n1), wilson_interval(k2, n2)
    d = p1 - p2
    return d, d - float(np.hypot(p1 - l1, u2 - p2)), d + float(np.hypot(u1 - p1, p2 - l2))


def _against_baselines(suite: Suite, records: list[dict], ours: str = "BridgePolicy") -> list[str]:
    """Per task and baseline: BridgePolicy's final success minus the baseline's, episodes pooled over seeds,
    with a 95% interval; a difference whose interval excludes 0 is marked."""
    others = [m for m in suite.methods if m != ours]
    if ours not in suite.methods or not others:
        return []
    lines = section(f"{ours} minus each baseline (final success, episodes pooled over seeds)", TEXT["pooled"],
                     ["baseline", *suite.tasks, "better / no difference / worse"])
    for other in others:
        cells, tally = [], [0, 0, 0]
        for task in suite.tasks:
            (k1, n1), (k2, n2) = _pooled(records, ours, task), _pooled(records, other, task)
            if not n1 or not n2:
                cells.append("-")
                continue
            d, lo, hi = difference_interval(k1, n1, k2, n2)
            text = f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]"
            separated = lo > 0 or hi < 0
            tally[0 if lo > 0 else 2 if hi < 0 else 1] += 1
            cells.append(f"**{text}**" if separated else text)
        lines.append(f"| {other} | " + " | ".join(cells) + f" | {tally[0]} / {tally[1]} / {tally[2]} |")
    return lines + [""]


def seed_spread_difference(ours: dict[str, list[float]], theirs: dict[str, list[float]]
                           ) -> tuple[float, float, float] | None:
    """The mean over tasks of one method's success minus another's (each task counted by the mean over its
    seeds), with a 95% Welch t interval whose variance comes from the spread of the per-seed rates (so it holds
    the training seeds' spread as well as the episodes' noise) and whose degrees of freedom are Satterthwaite's.
    None where a task has fewer than 2 seeds on either side; a zero-width interval where no rate varies. The
    interval is cut to [-1, 1], where a difference of success rates lies (with 2 seeds a task, t's quantile is
    large enough to reach past it)."""
    from scipy import stats

    if set(ours) != set(theirs) or not ours:
        raise ValueError(f"both methods need the same tasks, got {sorted(ours)} and {sorted(theirs)}")
    k = len(ours)
    parts = []  # (this mean's share of the difference's variance, its degrees of freedom)
    for task in ours:
        for values in (ours[task], theirs[task]):
            if len(values) < 2:
                return None
            parts.append((float(np.var(values, ddof=1)) / len(values) / k**2, len(values) - 1))
    d = float(np.mean([np.mean(ours[t]) for t in ours]) - np.mean([np.mean(theirs[t]) for t in ours]))
    var = sum(v for v, _ in parts)
    if var == 0:
        return d, d, d
    df = var**2 / sum(v**2 / nu for v, nu in parts if v > 0)
    half = float(stats.t.ppf(0.975, df)) * var**0.5
    return d, max(d - half, -1.0), min(d + half, 1.0)


def _over_tasks(suite: Suite, final: dict[str, dict[str, list[float]]], groups: dict[str, list[str]],
                ours: str = "BridgePolicy") -> list[str]:
    """BridgePolicy minus each baseline over each group's tasks and over all tasks, with intervals that count
    the spread between seeds (the per-task table above pools episodes and leaves that spread out)."""
    others = [m for m in suite.methods if m != ours]
    if ours not in suite.methods or not others:
        return []
    levels = [lv for lv in GROUPS if groups.get(lv)]
    columns = [(GROUP_TITLES[lv], groups[lv]) for lv in levels]
    if len(levels) > 1:
        columns.append((f"all {len(suite.tasks)} tasks", list(suite.tasks)))
    lines = section(f"{ours} minus each baseline over tasks (final success, with the spread between seeds)",
                     TEXT["over_tasks"], ["baseline", *(title for title, _ in columns)])
    for other in others:
        cells = []
        for _, tasks in columns:
            est = seed_spread_difference({t: final[ours][t] for t in tasks}, {t: final[other][t] for t in tasks})
            if est is None:
                cells.append("-")
                continue
            d, lo, hi = est
            text = f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]"
            cells.append(f"**{text}**" if lo > 0 or hi < 0 else text)
        lines.append(f"| {other} | " + " | ".join(cells) + " |")
    return lines + [""]


def _verdicts(suite: Suite, final: dict[str, dict[str, list[float]]], ours: str = "BridgePolicy") -> list[str]:
    """Every (task, baseline) where BridgePolicy's final success is not above the baseline's, said plainly."""
    if ours not in suite.methods:
        return []
    out = ["## Where BridgePolicy does not win (final success, mean over the seeds done)", ""]
    found = False
    for task in suite.tasks:
        if not final[ours][task]:
            continue
        mine = float(np.mean(final[ours][task]))
        for other in suite.methods:
            if other == ours or not final[other][task]:
                continue
            theirs = float(np.mean(final[other][task]))
            if theirs >= mine:
                found = True
                verb = "ties" if theirs == mine else "beats"
                out.append(f"- {task}: {other} {verb} BridgePolicy ({theirs:.2f} vs {mine:.2f}, "
                           f"{len(final[other][task])} and {len(final[ours][task])} seeds)")
    if not found:
        out.append("- nowhere among the cells done so far")
    return out + [""]


def _plot(suite: Suite, final: dict[str, dict[str, list[float]]], png: Path) -> None:
    """Bars of our final success (mean ± std over seeds), a circle for every seed's cell (so that 0.00 is
    not mistaken for "not run"), and the paper's number for the same task and method as a diamond."""
    with figure(png, (max(8, 1.3 * len(suite.tasks)), 4.4)) as (fig, ax):
        _draw_bars(suite, final, paper_results(), ax)


def _draw_bars(suite: Suite, final: dict[str, dict[str, list[float]]], paper: dict, ax) -> None:
    tasks, methods = list(suite.tasks), list(suite.methods)
    width = 0.8 / len(methods)
    x = np.arange(len(tasks))
    for i, m in enumerate(methods):
        mean = np.array([np.mean(final[m][t]) if final[m][t] else np.nan for t in tasks])
        std = [np.std(final[m][t]) if final[m][t] else 0 for t in tasks]
        ax.bar(x + i * width, mean, width, yerr=std, capsize=2, label=m)
        seeds = [(x[j] + i * width, v) for j, t in enumerate(tasks) for v in final[m][t]]
        if seeds:
            ax.plot(*zip(*seeds), "o", ms=3.5, mfc="white", mec="black", mew=0.6,
                    label="each seed" if i == 0 else None)
        ref = [paper.get(t, {}).get(m, [np.nan])[0] for t in tasks]
        ax.plot(x + i * width, ref, "D", ms=4, mfc="none", mec="black", mew=0.8,
                label="paper (3000 epochs)" if i == 0 else None)
    ax.set_xticks(x + 0.4 - width / 2)
    ax.set_xticklabels(tasks, rotation=30, ha="right")
    ax.set_ylabel("final success rate")
    ax.set_ylim(0, 1.05)
    entries = len(ax.get_legend_handles_labels()[1])
    per_row = max(1, min(entries, int(ax.figure.get_figwidth() / 1.25)))  # about 1.25 inches an entry at size 8
    ax.legend(fontsize=8, ncol=per_row, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    n = max((len(v) for per in final.values() for v in per.values()), default=0)
    ax.set_title(f"suite {suite.name}: final success, mean ± std over seeds (up to {n}) and each seed",
                 fontsize=10, pad=12 * (1 + math.ceil(entries / per_row)))


def curve_points(record: dict[str, Any]) -> list[tuple[int, float]]:
    """(step, success) of a cell: its periodic evaluations, then the final one at the last step."""
    pts = [(int(e["step"]), float(e["success_rate"])) for e in record["evaluations"]]
    if record.get("final_success_rate") is not None:
        pts.append((int(record["config"]["steps"]), float(record["final_success_rate"])))
    return pts


def _write_curve(suite: Suite, records: list[dict[str, Any]], out_md: Path) -> Path:
    """Success against training steps, one row per method (mean over the seeds done)."""
    curves: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        for step, rate in curve_points(r):
            curves[r["method"]][step].append(rate)
    steps = sorted({s for c in curves.values() for s in c})
    n_episodes, episodes = evaluation_words(suite)
    lines = [
        *_header(suite, records, "Learning curve",
                 after=f"Task: {', '.join(suite.tasks)}; {suite.episodes} demonstrations, {suite.n_points} points, "
                 f"preset `{suite.preset}` with {json.dumps(suite.train)}. " + TEXT["curve_lr"]), "",
        f"Success rate ({episodes}) of the EMA policy at each evaluation:", "",
        "| method | " + " | ".join(f"step {s}" for s in steps) + " |", "|---" * (len(steps) + 1) + "|",
    ]
    for method in suite.methods:
        if method in curves:
            row = [f"{np.mean(curves[method][s]):.2f}" if curves[method][s] else "-" for s in steps]
            lines.append(f"| {method} | " + " | ".join(row) + " |")
    lines.append("")
    finals = [r["final_success_rate"] for r in records if r.get("final_success_rate") is not None]
    if finals:
        from bridgepolicy.evaluate import wilson_interval

        rate = float(np.median(finals))
        lo, hi = wilson_interval(int(round(rate * n_episodes)), n_episodes)
        lines += [f"At {n_episodes} episodes per evaluation a success rate of {rate:.2f} has a 95% Wilson interval of "
                  f"{lo:.2f}-{hi:.2f}: two evaluations that differ by less than about {(hi - lo) / 2:.1f} do not tell "
                  "the budgets apart.", ""]
    if records:
        png = out_md.parent / "img" / f"{suite.name}_steps.png"
        _plot_curve(suite, curves, png, n_episodes)
        lines += [f"![success against training steps](img/{png.name})", ""]
    return write_page(out_md, lines)


def _plot_curve(suite: Suite, curves: dict[str, dict[int, list[float]]], png: Path, n_episodes: int) -> None:
    with figure(png, (7, 4)) as (fig, ax):
        for method in suite.methods:
            if method not in curves:
                continue
            steps = sorted(curves[method])
            ax.plot(steps, [np.mean(curves[method][s]) for s in steps], marker="o", label=method)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel(f"success rate ({n_episodes} episodes)")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"{', '.join(suite.tasks)}: success against training steps")
