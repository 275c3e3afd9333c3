"""The ablation axes, the heads with the aligner, the evaluation-only cells and the ablation report."""

import json
import re

import pytest
import torch

from bridgepolicy.ablations import AXES, SUITES, Axis, Variant, axes_suite, get_axis
from bridgepolicy.bench import SUITES as BENCH_SUITES
from bridgepolicy.bench import (
    cell_data, cell_env, cell_overrides, cells, check_configs, get_suite, only, result_path, run_suite, suite_status,
)
from bridgepolicy.bench_report import write_report
from bridgepolicy.cli import _bench_list
from bridgepolicy.policies import make_policy


def test_the_ablation_plan_runs_each_shared_cell_once_and_the_decisive_axes_first():
    suite = get_suite("ablations")
    plan = cells(suite)
    ids = [c.id for c in plan]
    assert len(ids) == len(set(ids)) == 319
    assert sum(c.eval_only for c in plan) == 72  # NFE: 3 tasks x 3 seeds x 2 methods x 4 values besides 10
    assert sum(len(a.cells()) for a in AXES) == 421  # so 102 cells are shared between axes
    # the Adroit twins (door and pen) of the four axes the paper ran on them: 24 + 6 + 20 + 8 cells of their own
    assert sum(c.task.startswith("adroit-") for c in plan) == 58
    # the default BridgePolicy cell of pick-place-wall, seed 0, stands in ten axes (all but demos) and runs once
    default = "pick-place-wall__BridgePolicy__seed0"
    assert sum(default in {c.id for c in a.cells()} for a in AXES) == 10 and ids.count(default) == 1
    # the decisive axes (heads, fusion, aligner) first, their MetaWorld cells seed by seed across the three, then
    # the Adroit twins' cells seed by seed; NFE last
    decisive = {c.id for name in ("heads", "fusion", "aligner", "heads-adroit", "fusion-adroit")
                for c in get_axis(name).cells()}
    assert set(ids[:len(decisive)]) == decisive and len(decisive) == 111
    first, then = plan[:81], plan[81:len(decisive)]
    assert not any(c.task.startswith("adroit-") for c in first) and all(c.task.startswith("adroit-") for c in then)
    for part in first, then:
        assert [c.seed for c in part] == sorted(c.seed for c in part)
    assert all(c.eval_only for c in plan[-72:])
    every_view = {c.id for name, s in SUITES.items() if name != "ablations" for c in cells(s)}
    assert every_view == set(ids) and {s.results_folder for s in SUITES.values()} == {"ablations"}
    assert len(check_configs(suite, plan)) == 319  # every cell's config is valid
    # a default cell's id names that cell only, not the variants that extend it
    assert [c.id for c in only(plan, [default])] == [default]


def test_a_variant_sets_only_what_its_column_names():
    suite = get_suite("ablations")
    by_id = {c.id: c for c in cells(suite)}
    base = cell_overrides(suite, by_id["coffee-push__BridgePolicy__seed1"])
    concat = cell_overrides(suite, by_id["coffee-pull__BridgePolicy__seed0__concat"])
    assert concat["policy"] == {"aligner": {"fusion": "concat"}} and base.get("policy", {}) == {}
    lam = cell_overrides(suite, by_id["coffee-push__BridgePolicy__seed1__lam30_gamma1e5"])
    assert lam["policy"] == {"lam": 30 / 255, "gamma": 1e5}
    assert {k: v for k, v in lam.items() if k != "policy"} == {k: v for k, v in base.items() if k != "policy"}
    demos = by_id["stick-pull__DP3__seed1__demos20"]
    assert cell_data(suite, demos) == (20, 256) and "episodes" not in cell_overrides(suite, demos)
    assert cell_data(suite, by_id["pick-place__DP3__seed0__points512"]) == (10, 512)
    assert cell_overrides(suite, by_id["coffee-pull__DP3+aligner__seed2"])["head"] == "diffusion-aligned"
    # the goal marker is a field of the environment the demonstrations are collected (and the policy evaluated) in
    shown = by_id["pick-place__DP3__seed1__goal_shown"]
    assert cell_env(shown) == {"hide_sites": False} and cell_data(suite, shown) == (10, 256)
    assert cell_overrides(suite, shown) == cell_overrides(suite, by_id["pick-place__DP3__seed1"])
    both = by_id["pick-place-wall__BridgePolicy__seed0__goal_shown_points512"]
    assert cell_env(both) == {"hide_sites": False} and cell_data(suite, both) == (10, 512)
    assert "coffee-pull__DP3__seed0__goal_shown" not in by_id  # its marker lies under the crop's floor
    assert cell_overrides(suite, by_id["adroit-door__BridgePolicy__seed1__l2"])["policy"] == {"loss": "l2"}
    assert cell_overrides(suite, by_id["adroit-pen__DP3__seed1__l1"])["policy"] == {"loss": "l1"}  # DP3's sweep
    assert base["precision"] == "bf16-encoders" and base["threads"] == 1  # the fast path


def _tiny(head: str, **extra):
    return make_policy(head, state_dim=3, action_dim=2, n_points=16, horizon=4, n_obs_steps=2, n_action_steps=2,
                       unet=dict(down_dims=[16, 32], step_embed_dim=16),
                       encoder=dict(point_hidden=[16], point_out=16, state_out=16),
                       **({"aligner": dict(point_hidden=[16])} if head.endswith("-aligned") else {}), **extra)


def _batch(B=8):
    g = torch.Generator().manual_seed(0)
    return {"observation.state": torch.rand(B, 2, 3, generator=g),
            "observation.point_cloud": torch.rand(B, 2, 16, 3, generator=g),
            "action": torch.rand(B, 4, 2, generator=g) * 2 - 1}


@pytest.mark.parametrize("head", ["diffusion-aligned", "regression-aligned"])
def test_a_head_with_the_aligner_reads_z_obs_and_trains_it_by_clip_until_it_is_frozen(head):
    policy, plain = _tiny(head, alpha=0.5), _tiny(head.removesuffix("-aligned"))
    def cond_width(p):  # what the U-Net's first FiLM layer reads
        return next(m.cond_encoder[1].in_features for m in p.unet.modules() if hasattr(m, "cond_encoder"))

    assert cond_width(policy) - cond_width(plain) == 4 * 2  # the flattened z_obs (H=4 x Da=2)
    assert policy.encoder.out_dim == plain.encoder.out_dim
    batch = _batch()
    policy.fit_normalizer({k: v.reshape(-1, v.shape[-1]) for k, v in batch.items()})
    policy.on_train_step(0, 100)
    torch.manual_seed(1)
    loss, m = policy(batch)
    assert loss.item() == pytest.approx((m["loss_head"] + 0.5 * m["loss_align"]).item(), rel=1e-6)
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.aligner.parameters())
    policy.zero_grad()
    policy.on_train_step(2, 100)  # past 50/3000 of 100 steps: frozen
    torch.manual_seed(1)
    loss, m = policy(batch)
    assert "loss_align" not in m and loss.item() == m["loss_head"].item()
    assert not any(p.requires_grad for p in policy.aligner.parameters())
    # the sampled chunk depends on the aligner's output
    obs = {k: v for k, v in batch.items() if k != "action"}
    policy.eval()
    a = policy.predict_action_chunk(obs, torch.Generator().manual_seed(0))
    with torch.no_grad():
        policy.aligner.point_proj.bias.add_(1.0)
    b = policy.predict_action_chunk(obs, torch.Generator().manual_seed(0))
    assert (a - b).abs().max() > 1e-4


def _smoke_axes():
    alpha = Axis("alpha", "alpha", "?", ("reach",), (0,),
                 (Variant("1.0"), Variant("0.0", "alpha0", sweep=(("policy.alpha", 0.0),))), default="1.0")
    nfe = Axis("nfe", "nfe", "?", ("reach",), (0,),
               tuple(Variant(str(n), "" if n == 10 else f"nfe{n}", m, () if n == 10 else ((key, n),), row=m)
                     for m, key in (("BridgePolicy", "policy.nfe"), ("DP3", "policy.num_inference_steps"))
                     for n in (1, 10)),
               default="10", eval_only=True)
    smoke = BENCH_SUITES["smoke"]
    return [alpha, nfe], axes_suite("smoke-ablations", [alpha, nfe], "A smoke-size ablation.", train=smoke.train,
                                    episodes=smoke.episodes, n_points=smoke.n_points, folder="smoke-ablations")


def _record(cell, rate: float, episodes: int = 20) -> dict:
    return {"cell": cell.id, "task": cell.task, "method": cell.method, "seed": cell.seed, "sweep": list(cell.sweep),
            "final_success_rate": rate, "config": {"eval": {"episodes": episodes}}}


def test_the_reading_takes_the_seed_spread_once_every_task_has_two_seeds_and_names_what_moves_success():
    from bridgepolicy.ablation_report import reading
    from bridgepolicy.bench import Cell

    off = Variant("off", "off", sweep=(("policy.alpha", 0.0),))
    axis = Axis("x", "x", "?", ("a", "b"), (0, 1), (Variant("on"), off, Variant("DP3", method="DP3")), default="on")
    rates = {("on", "a"): [0.5, 0.6], ("on", "b"): [0.4, 0.5], ("off", "a"): [0.9, 0.95], ("off", "b"): [0.85, 0.9],
             ("DP3", "a"): [0.5, 0.55], ("DP3", "b"): [0.45, 0.5]}
    records = {}
    for v in axis.variants:
        for task in axis.tasks:
            for seed in axis.seeds:
                cell = Cell(task, v.method, seed, v.sweep, v.label)
                records[cell.id] = _record(cell, rates[(v.column, task)][seed])
    text = reading([axis], records, {}, 12, 12)
    row = next(line for line in text if line.startswith("| x | off | 4 (2 of 2) | "))
    # pooled: 72 of 80 episodes against 40 of 80; over the tasks: (0.925 + 0.875) / 2 - (0.55 + 0.45) / 2
    assert row.startswith("| x | off | 4 (2 of 2) | **+0.40 [") and row.count("**+0.40 [") == 2
    assert text[-2] == "A default changes only where a setting beats it with an interval (with the seed spread) " \
                       "above 0; these do: x off " + row.split(" | ")[-1].strip(" |*") + ". Every cell on this page " \
                       "ran on the defaults its tables name."
    rows = [line for line in text if line.startswith("| x | ")]
    assert len(rows) == 3  # one against the default (DP3's own column is no setting of BridgePolicy's), two against DP3
    dp3 = rows[1:]
    assert [line.split(" | ")[1] for line in dp3] == ["default", "off"]
    assert dp3[0].split(" | ")[3].startswith("+0.00 [")  # 40 of 80 successes on both sides
    assert "With the seed spread, 1 of the 2 settings that have 2 seeds on every task differ from DP3 outside the " \
           "interval: x off +0.40 [" in "\n".join(text)

    worse = {cid: {**r, "final_success_rate": 1.0 - r["final_success_rate"]} if cid.endswith("__off") else r
             for cid, r in records.items()}  # off far below the default: a worse setting changes no default
    text_worse = reading([axis], worse, {}, 12, 12)
    assert next(line for line in text_worse if line.startswith("| x | off | 4 (2 of 2) | ")).count("**-0.40 [") == 2
    assert text_worse[-2].endswith("none beats the defaults the tables have now.")

    records.pop(Cell("b", "BridgePolicy", 1, off.sweep, "off").id)  # task b has one pair left: no seed spread
    text = reading([axis], records, {}, 11, 12)
    assert next(line for line in text if line.startswith("| x | off | 3 (2 of 2) | ")).endswith(" | - |")
    assert text[-2].endswith("none beats the defaults the tables have now.") and text[2].startswith("Provisional: 11 of 12")


def test_the_reading_sets_each_suspect_default_against_its_variants_and_says_which_changed():
    from bridgepolicy.ablation_report import reading
    from bridgepolicy.bench import Cell

    l2 = Variant("L2", "l2", sweep=(("policy.loss", "l2"),))
    axis = Axis("loss-adroit", "loss", "?", ("door", "pen"), (0, 1), (Variant("L1"), l2), default="L2")
    text = "\n".join(reading([axis], {}, {}, 0, 8))
    assert "(`ablate-aligner`); the L1 loss on Adroit" in text
    assert "Against freezing at 33 steps: no pair yet." in text
    assert "Against L2, Adroit's default now: no pair yet." in text and "Changed so far" not in text
    rates = {"L1": [0.0, 0.0, 0.25, 0.30], "L2": [0.55, 0.60, 0.30, 0.25]}  # door seeds 0-1, then the pen's
    records = {}
    for v in axis.variants:
        for i, (task, seed) in enumerate((t, s) for t in axis.tasks for s in axis.seeds):
            cell = Cell(task, v.method, seed, v.sweep, v.label)
            records[cell.id] = _record(cell, rates[v.column][i])
    text = "\n".join(reading([axis], records, {}, 8, 8))
    # 11 of 80 episodes against 34 of 80 pooled; over the tasks (0.0 + 0.275) / 2 - (0.575 + 0.275) / 2
    assert "Against L2, Adroit's default now: L1 -0.29 [" in text and "pooled (4 pairs), -0.29 [" in text
    assert "none beats the defaults the tables have now." in text  # a setting worse than its default changes nothing
    text = "\n".join(reading([get_axis("loss-adroit")], {}, {}, 0, 16))
    assert "Changed so far: `ablate-loss-adroit`'s default, L2, was L1 for BridgePolicy" in text


def test_a_smoke_ablation_runs_evaluates_saved_policies_and_reports_the_files_numbers(tmp_path, capsys):
    axes, suite = _smoke_axes()
    results, data, runs = tmp_path / "results", tmp_path / "data", tmp_path / "runs"
    done = run_suite(suite, results, data, runs, jobs=2)  # two workers: each trains a cell, then evaluates its policy
    assert sorted(r["cell"] for r in done) == sorted(c.id for c in cells(suite)) and len(done) == 5
    by_cell = {r["cell"]: r for r in done}
    evaluated = [r for r in done if r.get("evaluates")]
    assert len(evaluated) == 2 and all(by_cell[r["evaluates"]]["finished_at"] <= r["started_at"] for r in evaluated)
    # each right after its source, by the same worker (records come back by worker, in the order it ran them)
    assert all(done[done.index(by_cell[r["evaluates"]]) + 1] is r for r in evaluated)
    nfe1 = by_cell["reach__BridgePolicy__seed0__nfe1"]
    assert nfe1["evaluates"] == "reach__BridgePolicy__seed0"
    assert nfe1["source_policy_final_success_rate"] == by_cell["reach__BridgePolicy__seed0"]["final_success_rate"]
    assert nfe1["config"]["policy"]["nfe"] == 1 and nfe1["evaluations"] == [] and nfe1["steps_this_run"] == 0
    # --list names the policy an evaluation-only cell evaluated (it has no best-5), and counts the cells to train
    capsys.readouterr()
    _bench_list(suite, suite_status(suite, results, runs))
    listed = capsys.readouterr().out.splitlines()
    assert f"final {nfe1['final_success_rate']:.2f}  evaluates reach__BridgePolicy__seed0  " in \
        next(line for line in listed if "reach__BridgePolicy__seed0__nfe1 " in line)
    assert listed[-1] == f"suite {suite.name}: 5 of 5 cells done"
    ev = json.loads((runs / "reach__BridgePolicy__seed0__nfe1" / "eval" / "eval.json").read_text())
    assert nfe1["final_success_rate"] == ev["success_rate"] and ev["episodes"] == 2
    assert by_cell["reach__BridgePolicy__seed0__alpha0"]["config"]["policy"]["alpha"] == 0.0

    # the report's numbers are the files'
    out = write_report(suite, [results], tmp_path / "docs" / "ablations.md")
    assert out.name == "ablations.md"
    text = out.read_text()
    assert "Cells done: 5 of 5 (3 trained, 2 evaluation-only)" in text
    for rec in done:
        label = rec.get("label", "")
        axis = axes[1] if label.startswith("nfe") or (not label and rec["method"] == "DP3") else axes[0]
        section = text[text.index(f"(`ablate-{axis.name}`)"):]
        section = section[:section.index("The difference to the default")]
        row = next(line for line in section.splitlines() if line.startswith("| reach |")
                   and (axis is axes[0] or f"| {rec['method']} |" in line))
        assert f"{rec['final_success_rate']:.2f} (n=1)" in row
    d = by_cell["reach__BridgePolicy__seed0__alpha0"]["final_success_rate"] - \
        by_cell["reach__BridgePolicy__seed0"]["final_success_rate"]
    assert re.search(r"\| 0\.0 \| \**" + re.escape(f"{d:+.2f} ["), text)  # the alpha=0 row of the differences
    assert (tmp_path / "docs" / "img" / "ablation_alpha.png").is_file()
    reading = text[text.index("## The reading"):].splitlines()
    assert "Every axis is complete." in reading
    assert next(line for line in reading if line.startswith("| alpha | 0.0 | 1 (1 of 1) | ")).count(f"{d:+.2f} [") == 1
    lead = by_cell["reach__BridgePolicy__seed0"]["final_success_rate"] - by_cell["reach__DP3__seed0"]["final_success_rate"]
    assert f"{lead:+.2f} [" in next(line for line in reading if line.startswith("| alpha | default | 1 (1 of 1) | "))

    # a cell's file made by another suite with this configuration is named; with another one it is refused
    borrowed = result_path(results, cells(suite)[1])
    rec = json.loads(borrowed.read_text())
    borrowed.write_text(json.dumps({**rec, "suite": "elsewhere", "config": {**rec["config"], "out": "/else"}}))
    text = write_report(suite, [results], tmp_path / "docs" / "ablations.md").read_text()
    assert "- 1 cell is suite `elsewhere`'s" in text and "reach__BridgePolicy__seed0__alpha0;" in text
    borrowed.write_text(json.dumps({**rec, "suite": "elsewhere", "config": {**rec["config"], "lr": 1.0}}))
    with pytest.raises(ValueError, match="alpha0: its file comes from suite 'elsewhere' with another configuration"
                                         " than this suite's \\(lr differ\\)"):
        write_report(suite, [results], tmp_path / "docs" / "ablations.md")
    borrowed.write_text(json.dumps(rec))

    # a new machine: the trained policy is gone; the evaluation-only cell trains its source again first and
    # leaves the source's result file as it was
    import shutil

    source_file = result_path(results, cells(suite)[0])
    before = source_file.read_text()
    shutil.rmtree(runs / "reach__BridgePolicy__seed0")
    result_path(results, next(c for c in cells(suite) if c.label == "nfe1" and c.method == "BridgePolicy")).unlink()
    capsys.readouterr()
    _bench_list(suite, suite_status(suite, results, runs))  # --list counts the source to train again
    assert "h to go for the 1 cell to train (1 of them again, for the policies that evaluations read), and 1 " \
           "evaluation-only cell (about " in capsys.readouterr().out.splitlines()[-1]
    again = run_suite(suite, results, data, runs)
    assert [r["cell"] for r in again] == ["reach__BridgePolicy__seed0", "reach__BridgePolicy__seed0__nfe1"]
    assert "trained again for its policy; its result file stays" in capsys.readouterr().out
    assert source_file.read_text() == before
    # deterministic training: the policy trained again is the one evaluated before
    assert again[1]["source_policy_final_success_rate"] == json.loads(before)["final_success_rate"]
    assert again[1]["final_success_rate"] == nfe1["final_success_rate"]

    # a deadline that holds an evaluation but not a cell that trains (an hour each, say): the evaluation is priced
    # by the evaluation done (DP3's), so it runs
    for path in results.glob("*.json"):
        if not (rec := json.loads(path.read_text())).get("evaluates"):
            path.write_text(json.dumps({**rec, "cell_seconds": 3600.0}))
    result_path(results, next(c for c in cells(suite) if c.label == "nfe1" and c.method == "BridgePolicy")).unlink()
    capsys.readouterr()
    _bench_list(suite, suite_status(suite, results, runs))
    dp3_eval = json.loads(result_path(results, next(c for c in cells(suite) if c.eval_only and c.method == "DP3"))
                          .read_text())["cell_seconds"]
    assert capsys.readouterr().out.splitlines()[-1] == \
        f"suite {suite.name}: 4 of 5 cells done, and 1 evaluation-only cell (about {dp3_eval:.0f} s more at their " \
        "median time)"
    # in a process whose torch has other threads than the cell's (a worker that trained nothing before it)
    threads, other = torch.get_num_threads(), json.loads(before)["config"]["threads"] + 1
    torch.set_num_threads(other)
    try:
        late = run_suite(suite, results, data, runs, minutes=10, jobs=1)
    finally:
        torch.set_num_threads(threads)
    assert [r["cell"] for r in late] == ["reach__BridgePolicy__seed0__nfe1"]
    # it evaluates on its config's threads, as its source trained, not on the process's
    assert late[0]["machine"]["threads"] == late[0]["config"]["threads"] != other


def test_the_protocol_names_the_demonstrations_the_variants_share_and_not_those_a_variant_collects_itself():
    from bridgepolicy.ablation_report import shared_datasets

    plan = {c.id: c for c in get_axis("goal-marker").cells()}

    def rec(cell_id, sha, episodes=10, n_points=256):
        return {"cell": cell_id, "task": plan[cell_id].task,
                "dataset": {"episodes": episodes, "n_points": n_points, "sha256": sha}}

    records = [rec("pick-place__BridgePolicy__seed0", "aaa"), rec("pick-place__DP3__seed1", "aaa"),
               rec("pick-place__DP3__seed0__goal_shown", "bbb")]  # clouds with the marker: a set of its own
    assert shared_datasets(records, plan) == {"pick-place": "aaa"}
    records.append(rec("pick-place__DP3__seed0", "ccc"))  # a shared cell on another set is not comparable
    with pytest.raises(ValueError, match="the pick-place cells were trained on different demonstrations"):
        shared_datasets(records, plan)


def test_an_adroit_twin_has_a_table_of_its_own_with_its_axis_s_variants_on_adroit_s_tuned_loss(tmp_path):
    from bridgepolicy.ablation_report import axis_section

    heads, twin = get_axis("heads"), get_axis("heads-adroit")
    assert twin.tasks == ("adroit-door", "adroit-pen") and twin.seeds == heads.seeds == (0, 1, 2)
    assert SUITES["ablate-heads-adroit"].plan == tuple(twin.cells())
    # BridgePolicy's columns train on L2 there, the other heads as on MetaWorld
    tuned = {v.column: (v.sweep, v.label) for v in twin.variants}
    assert tuned["Bridge"] == ((("policy.loss", "l2"),), "l2")
    assert {c: tuned[c] for c in ("Regression", "Diffusion", "DP3 (no aligner)")} == {
        v.column: (v.sweep, v.label) for v in heads.variants if v.method != "BridgePolicy"}
    concat = next(v for v in get_axis("fusion-adroit").variants if v.column == "Concatenation")
    assert concat.label == "concat_l2" and concat.sweep == (("policy.aligner.fusion", "concat"), ("policy.loss", "l2"))
    # the L1/L2 axis, where that default came from, keeps BridgePolicy's L1 and has DP3's matching sweep as a row
    loss = get_axis("loss-adroit")
    assert (loss.default, loss.rows) == ("L2", ["BridgePolicy", "DP3"])
    ids = {c.id for c in loss.cells()}
    assert {"adroit-door__BridgePolicy__seed0", "adroit-door__BridgePolicy__seed0__l2",
            "adroit-door__DP3__seed0__l1", "adroit-door__DP3__seed0"} <= ids
    assert "adroit-door__BridgePolicy__seed0__l2" in {c.id for c in twin.cells()}  # the default cell, shared
    text = "\n".join(axis_section(loss, {}, tmp_path))
    assert "Cells done: 0 of 16 (2 tasks x 4 variants x seeds 0/1)" in text and "The default is **L2**" in text
    assert "| Adroit Door | 0.84 | 0.83 |" in text and "| mean of the 2 tasks | DP3 | - | - |" in text
    assert "coffee-push" not in text  # MetaWorld's rows stay in the MetaWorld axis's table


def test_an_axis_table_sets_a_variant_against_the_default_on_the_seeds_both_have(tmp_path):
    from bridgepolicy.ablation_report import axis_section
    from bridgepolicy.bench import Cell

    off_variant = Variant("off", "off", sweep=(("policy.alpha", 0.0),))
    axis = Axis("x", "x", "?", ("a",), (0, 1, 2), (Variant("on"), off_variant), default="on")
    records = {}
    for seed, rate in enumerate([0.25, 0.30, 0.50]):  # the default on three seeds, the last one a good seed
        cell = Cell("a", "BridgePolicy", seed, (), "")
        records[cell.id] = _record(cell, rate)
    off = Cell("a", "BridgePolicy", 2, (("policy.alpha", 0.0),), "off")
    records[off.id] = _record(off, 0.60)  # the variant on the good seed alone
    text = axis_section(axis, records, tmp_path)
    assert "| a | 0.35±0.11 (n=3) | 0.60 (n=1) |" in text
    # 0.60 - 0.50 on seed 2, not 0.60 - 0.35 against the mean of three seeds
    assert next(line for line in text if line.startswith("| off | ")).startswith("| off | +0.10 [")
    # the mean row, too, sets the variant beside the default on seed 2 alone, not beside the mean of three
    assert "| mean of the 1 tasks | 0.50 | 0.60 |" in text


def test_a_sampling_step_is_set_against_the_policy_it_evaluated_when_its_source_was_trained_again(tmp_path):
    from bridgepolicy.ablation_report import as_evaluated, axis_section
    from bridgepolicy.bench import Cell

    axis = Axis("steps", "steps", "?", ("a",), (0, 1),
                tuple(Variant(str(n), "" if n == 10 else f"nfe{n}", sweep=() if n == 10 else (("policy.nfe", n),))
                      for n in (1, 10)), default="10", eval_only=True)
    records = {}
    for seed, (file_rate, read_rate, nfe1_rate) in enumerate([(0.30, 0.20, 0.10), (0.40, 0.40, 0.60)]):
        source = Cell("a", "BridgePolicy", seed, (), "")
        nfe1 = Cell("a", "BridgePolicy", seed, (("policy.nfe", 1),), "nfe1", eval_only=True)
        records[source.id] = _record(source, file_rate)
        records[nfe1.id] = {**_record(nfe1, nfe1_rate), "evaluates": source.id,
                            "source_policy_final_success_rate": read_rate}  # seed 0's policy was trained again
    text = axis_section(axis, records, tmp_path)
    # the default column holds the policies evaluated (0.20 and 0.40), not seed 0's file (0.30)
    assert "| a | 0.35±0.25 (n=2) | 0.30±0.10 (n=2) |" in text
    said = "(1 of the 2 policies evaluated) the one trained again stands in: a BridgePolicy seed 0 0.20 (its file 0.30)"
    assert any(said in line for line in text)
    # pooled over the seeds: (0.10 + 0.60) - (0.20 + 0.40), not - (0.30 + 0.40), which is 0
    assert next(line for line in text if line.startswith("| 1 | ")).startswith("| 1 | +0.05 [")
    assert as_evaluated(get_axis("heads"), records) == (records, [])  # an axis that trains has nothing to stand in

    # two evaluations of one source that read different policies cannot share a default
    nfe2 = Cell("a", "BridgePolicy", 0, (("policy.nfe", 2),), "nfe2", eval_only=True)
    axis2 = Axis("steps", "steps", "?", ("a",), (0, 1), (*axis.variants, Variant("2", "nfe2", sweep=nfe2.sweep)),
                 default="10", eval_only=True)
    records[nfe2.id] = {**_record(nfe2, 0.3), "evaluates": "a__BridgePolicy__seed0",
                        "source_policy_final_success_rate": 0.30}
    with pytest.raises(ValueError, match=r"the evaluations of a__BridgePolicy__seed0 read policies of different final "
                                         r"success \(a__BridgePolicy__seed0__nfe1 read one of 0.20; "
                                         r"a__BridgePolicy__seed0__nfe2 read one of 0.30\)"):
        as_evaluated(axis2, records)
