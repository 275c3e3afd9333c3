"""The benchmark runner and its report, on a seconds-long suite."""

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from bridgepolicy.bench import (SUITES, CellCosts, cells, cpu_label, expected_cell_seconds, get_suite, only, run_suite,
                               shard, this_cpu)
from bridgepolicy.configs import parse_sweep
from bridgepolicy.bench_report import default_report_path, paper_results
from bridgepolicy.cli import main
from bridgepolicy.data.dataset import load_dataset


def test_cells_cover_the_suite_and_any_number_of_shards_holds_each_cell_exactly_once():
    suite = get_suite("cpu8")
    all_cells = cells(suite)
    assert len(all_cells) == 8 * 6 * 3 and len({c.id for c in all_cells}) == 144  # 6 methods: DP and VITA too
    for n in (1, 2, 3, 5, 7, 144, 150):  # any number of shards, more shards than cells included
        parts = [shard(all_cells, f"{i}/{n}") for i in range(n)]
        together = [c for p in parts for c in p]
        assert len(together) == 144 and sorted(c.id for c in together) == sorted(c.id for c in all_cells)
        assert max(len(p) for p in parts) - min(len(p) for p in parts) <= 1  # as even as they can be
    swept = cells(suite, {"policy.lam": [0.1, 0.2]})
    assert len(swept) == 288 and swept[0].id.endswith("__policy.lam=0.1")
    with pytest.raises(ValueError, match="I/N"):
        shard(all_cells, "3/3")


def test_cells_can_be_named_one_by_one_and_a_wrong_name_gets_the_close_ones():
    all_cells = cells(get_suite("cpu8"))
    picked = only(all_cells, ["door-open__DP3__seed2", "dial-turn__BridgePolicy__seed0"])
    assert [c.id for c in picked] == ["dial-turn__BridgePolicy__seed0", "door-open__DP3__seed2"]  # suite order
    assert only(all_cells, None) == all_cells
    swept = only(cells(get_suite("cpu8"), {"precision": ["fp32", "bf16"]}), ["door-open__DP3__seed2"])
    assert [c.id for c in swept] == ["door-open__DP3__seed2__precision=fp32", "door-open__DP3__seed2__precision=bf16"]
    with pytest.raises(ValueError, match="did you mean door-open__BridgePolicy__seed"):
        only(all_cells, ["door-open__Bridge__seed0"])


def test_sweep_values_parse_as_json_where_they_can():
    assert parse_sweep(["policy.lam=0.118,0.196", "policy.loss=l1,l2", "policy.aT_as_input=true,false"]) == {
        "policy.lam": [0.118, 0.196], "policy.loss": ["l1", "l2"], "policy.aT_as_input": [True, False]}
    with pytest.raises(ValueError, match="KEY=V1,V2"):
        parse_sweep(["policy.lam"])


def test_cell_costs_count_only_cells_that_ran_in_one_go_in_their_medians():
    def rec(method, seconds, steps_this_run, per_step):
        return {"method": method, "cell_seconds": seconds, "steps_this_run": steps_this_run, "config": {"steps": 10},
                "seconds_per_step": per_step, "final_eval_seconds": 30.0, "machine": {"cpus": 2}}

    records = [rec("A", 100, 10, 0.2), rec("A", 300, 10, 0.4), rec("B", 200, 10, 0.3), rec("B", 5, 2, 9.9)]
    cost = CellCosts.of(records)
    assert (cost.cells, cost.whole_cells, cost.median_cell_seconds) == (4, 3, 200)
    assert cost.median_step_seconds == {"A": pytest.approx(0.3), "B": 0.3}  # the resumed cell left out
    assert cost.total_seconds == 605 and cost.cpus == ["2"]
    assert cost.cpu_models == {"": 4}  # files that do not name their CPU


def test_a_cells_expected_time_is_its_methods_on_this_cpu_then_this_kind_then_any():
    fast, slow = {"cpu": "X", "cpu_capability": "AVX512", "bf16_units": True}, {"cpu": "X", "cpu_capability": "AVX2"}
    # two AVX2 machines of one model name; only their cpu_id tells them apart, and only newer files have one
    slow_a, slow_b = {**slow, "cpu_id": "AuthenticAMD 23/49/0"}, {**slow, "cpu_id": "AuthenticAMD 25/1/1"}

    def rec(method, seconds, machine, steps_this_run=10):
        return {"method": method, "cell_seconds": seconds, "steps_this_run": steps_this_run, "config": {"steps": 10},
                "machine": machine}

    records = [rec("DP", 3000, fast), rec("DP", 5000, fast), rec("DP", 9000, slow), rec("DP3", 600, fast),
               rec("DP3", 900, slow), rec("DP3", 1, slow, steps_this_run=3),  # the last resumed: left out
               rec("VITA", 2400, slow_a), rec("VITA", 800, slow_b), rec("VITA", 900, slow_b)]
    assert cpu_label(slow) == cpu_label(slow_a) == "X (AVX2, no bf16 units)"
    assert expected_cell_seconds(records, "DP", slow) == 9000  # DP's on this kind of CPU
    assert expected_cell_seconds(records, "DP", slow_b) == 9000  # no DP file names this cpu_id: this kind's
    assert expected_cell_seconds(records, "DP", fast) == 4000
    assert expected_cell_seconds(records, "DP", {"cpu": "Y"}) == 5000  # DP's on any
    assert expected_cell_seconds(records, "VITA", slow_b) == 850  # VITA's on this very CPU
    assert expected_cell_seconds(records, "VITA", slow_a) == 2400
    assert expected_cell_seconds(records, "VITA", slow) == 900  # VITA's on this kind, both machines
    assert expected_cell_seconds(records, "Simple DP3", slow_b) == 850  # every method's on this very CPU
    assert expected_cell_seconds(records, "Simple DP3", slow) == 900  # every method's on this kind
    assert expected_cell_seconds(records, "Simple DP3", {"cpu": "Y"}) == 1650  # every method's on any
    assert expected_cell_seconds([], "DP", slow) is None


def test_a_cells_expected_time_is_that_of_cells_with_its_cloud_size_where_some_are_done():
    machine = {"cpu": "X", "cpu_capability": "AVX512"}

    def rec(method, seconds, n_points):
        return {"method": method, "cell_seconds": seconds, "steps_this_run": 10, "config": {"steps": 10},
                "machine": machine, "dataset": {"n_points": n_points}}

    records = [rec("DP3", 1800, 512), rec("DP3", 1700, 512), rec("DP3", 1000, 256), rec("BridgePolicy", 1100, 256)]
    assert expected_cell_seconds(records, "DP3", machine) == 1700  # every DP3 cell
    assert expected_cell_seconds(records, "DP3", machine, 256) == 1000
    assert expected_cell_seconds(records, "DP3", machine, 512) == 1750
    assert expected_cell_seconds(records, "BridgePolicy", machine, 512) == 1100  # none of that size: the method's
    assert expected_cell_seconds(records, "VITA", machine, 512) == 1750  # every method's of that size


def test_an_evaluation_only_cell_is_priced_by_the_evaluations_done_not_by_the_cells_that_trained():
    here, other = {"cpu": "X", "cpu_capability": "AVX2", "cpu_id": "A 1/1/1"}, {"cpu": "Y"}

    def trained(seconds, eval_seconds):
        return {"method": "DP3", "cell_seconds": seconds, "steps_this_run": 10, "config": {"steps": 10},
                "machine": here, "final_eval_seconds": eval_seconds}

    def evaluated(seconds, machine=here):
        return {"method": "DP3", "cell_seconds": seconds, "steps_this_run": 0, "config": {"steps": 10},
                "machine": machine, "evaluates": "t__DP3__seed0"}

    records = [trained(1200, 60), trained(1300, 80)]
    assert expected_cell_seconds(records, "DP3", here) == 1250
    # before any evaluation-only cell is done: the final evaluations of the cells that trained
    assert expected_cell_seconds(records, "DP3", here, eval_only=True) == 70
    records += [evaluated(150), evaluated(250), evaluated(30, other)]
    assert expected_cell_seconds(records, "DP3", here, eval_only=True) == 200  # this CPU's evaluations
    assert expected_cell_seconds(records, "DP3", other, eval_only=True) == 30
    assert expected_cell_seconds(records, "BridgePolicy", here, eval_only=True) == 200  # every method's, this CPU's
    assert expected_cell_seconds(records, "DP3", here) == 1250  # an evaluation never prices a cell that trains
    assert expected_cell_seconds([], "DP3", here, eval_only=True) is None


WORKERS_SCRIPT = """
import time
from bridgepolicy.bench import worker_pool

with worker_pool(2) as pool:
    pool.apply(abs, (1,))  # a worker has started
    pool.apply_async(time.sleep, (300,))
    print("ready", flush=True)
    time.sleep(300)
"""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the workers' states from /proc")
def test_a_bench_killed_outright_takes_its_workers_with_it():
    # a worker left running would go on training into the run folders that the rerun trains into too
    proc = subprocess.Popen([sys.executable, "-c", WORKERS_SCRIPT], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(1.0)
        workers = {int(c) for t in Path(f"/proc/{proc.pid}/task").iterdir()
                   for c in (t / "children").read_text().split()}
        assert len(workers) >= 2  # the two workers (and the pool's resource tracker)
        proc.kill()  # SIGKILL: nothing in the bench process runs to end them
        proc.wait()
        deadline = time.monotonic() + 20
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert [w for w in workers if _alive(w)] == []
    finally:
        proc.kill()


def test_this_cpu_names_the_model_and_its_family_numbers():
    machine = this_cpu()
    assert machine["cpu"] and isinstance(machine["bf16_units"], bool)
    info = Path("/proc/cpuinfo")
    if info.is_file() and "cpu family" in info.read_text():  # x86 Linux: "GenuineIntel 6/106/6"
        assert re.fullmatch(r"\S+ \d+/\d+/\d+", machine["cpu_id"]), machine["cpu_id"]
    else:
        assert machine["cpu_id"] == ""


def test_each_suite_has_a_report_of_its_own():
    paths = {name: default_report_path(suite) for name, suite in SUITES.items() if name != "smoke"}
    assert paths["cpu8"].name == "results.md" and paths["curve"].name == "learning-curve.md"
    assert paths["curve-stick-pull"].name == "learning-curve-stick-pull.md"
    assert paths["cpu8-fast"].name == "results-cpu8-fast.md"
    assert len(set(paths.values())) == len(paths)


def test_the_paper_numbers_are_there_for_every_task_of_the_cpu_suite():
    paper = paper_results()
    for task in SUITES["cpu8"].tasks:
        assert {"BridgePolicy", "DP3", "Simple DP3", "FlowPolicy"} <= set(paper[task])
    assert paper["door-open"]["BridgePolicy"] == [1.0, 0.0] and paper["door-open"]["DP3"] == [0.86, 0.01]


def test_a_suite_runs_skips_finished_cells_and_reports(tmp_path, capsys):
    root = tmp_path / "bench"
    # a run given a few minutes starts the first cell (nothing says how long one takes yet), then stops
    # before a second one that would not fit
    assert main(["bench", "--suite", "smoke", "--root", str(root), "--minutes", "0.001"]) == 0
    out = capsys.readouterr().out
    assert [p.name for p in (root / "results" / "smoke").glob("*.json")] == ["reach__BridgePolicy__seed0.json"]
    assert "bench smoke: stopping with 1 cell to do: the next would take about" in out
    assert main(["bench", "--suite", "smoke", "--root", str(root)]) == 0
    files = sorted((root / "results" / "smoke").glob("*.json"))
    assert [f.name for f in files] == ["reach__BridgePolicy__seed0.json", "reach__DP3__seed0.json"]
    rec = json.loads(files[0].read_text())
    assert rec["method"] == "BridgePolicy" and rec["config"]["head"] == "bridge" and rec["config"]["steps"] == 4
    final_eval = json.loads((root / "runs" / "smoke" / "reach__BridgePolicy__seed0" / "eval" / "eval.json").read_text())
    assert rec["final_success_rate"] == final_eval["success_rate"] and rec["versions"]["torch"] == "2.13.0+cpu"
    assert rec["dataset"]["episodes"] == 2 and rec["cell_seconds"] > 0 and rec["steps_this_run"] == 4
    # each suite trains in its own folder: a cell of the same task, method and seed in another suite
    # (a longer budget, say) must not resume from this one's checkpoints
    assert rec["config"]["out"] == str(root / "runs" / "smoke" / "reach__BridgePolicy__seed0")
    capsys.readouterr()
    assert run_suite(get_suite("smoke"), root / "results" / "smoke", root / "data", root / "runs") == []  # all done
    # --list says where each cell stands: a lost result file leaves the cell "started" at its last checkpoint
    (root / "results" / "smoke" / "reach__DP3__seed0.json").rename(tmp_path / "dp3.json")
    assert main(["bench", "--suite", "smoke", "--root", str(root), "--list"]) == 0
    listing = capsys.readouterr().out.splitlines()
    assert listing[0].startswith("done     reach__BridgePolicy__seed0")
    assert f"final {rec['final_success_rate']:.2f}" in listing[0]
    assert listing[1].split() == ["started", "reach__DP3__seed0", "newest", "checkpoint", "at", "step", "4"]
    assert listing[2].startswith("suite smoke: 1 of 2 cells done; at the median time so far of each method's cells "
                                 "(this CPU's where it has some), about ")
    assert listing[2].endswith("h to go for the 1 cell to train (DP3: none done yet, counted at the median of all)")
    (tmp_path / "dp3.json").rename(root / "results" / "smoke" / "reach__DP3__seed0.json")
    out = tmp_path / "docs" / "results.md"
    assert main(["bench-report", "--suite", "smoke", "--root", str(root), "--out", str(out)]) == 0
    text = out.read_text()
    assert "MetaWorld Easy" in text and "BridgePolicy (final)" in text and "BridgePolicy (paper)" in text
    assert "Cells done: 2 of 2" in text and (tmp_path / "docs" / "img" / "results_smoke.png").is_file()
    assert "## Where BridgePolicy does not win" in text
    b, d = (json.loads(f.read_text())["final_success_rate"] for f in files)
    assert (f"- reach: DP3 {'ties' if d == b else 'beats'} BridgePolicy" in text) == (d >= b)
    # the cost of the cells, from the files
    recs = [json.loads(f.read_text()) for f in files]
    minutes = np.median([r["cell_seconds"] for r in recs]) / 60
    assert f"a median cell took {minutes:.1f} min (2 cells that ran in one go)" in text
    assert f"BridgePolicy {recs[0]['seconds_per_step']:.2f}, DP3 {recs[1]['seconds_per_step']:.2f}" in text
    # and the CPU they ran on, which the files name
    machine = recs[0]["machine"]
    assert machine["cpu"] and machine["cpu_capability"] and isinstance(machine["bf16_units"], bool)
    cpu = f"{machine['cpu']} ({machine['cpu_capability']}, {'' if machine['bf16_units'] else 'no '}bf16 units)"
    assert f"(CPU: {cpu} 2 cells; seconds differ between CPUs)" in text
    # the table's numbers are the files' numbers
    for f in files:
        r = json.loads(f.read_text())
        row = next(line for line in text.splitlines() if line.startswith(f"| {r['method']} (final)"))
        assert f"| {r['final_success_rate']:.2f} (n=1) |" in row


def test_a_cell_whose_own_pace_would_pass_the_minutes_stops_with_its_checkpoint_and_a_rerun_resumes_it(
        tmp_path, capsys):
    root, cell = tmp_path / "bench", "reach__BridgePolicy__seed0__steps=40"
    args = ["bench", "--suite", "smoke", "--root", str(root), "--cell", cell, "--sweep", "steps=40"]
    # nothing says how long a cell takes, so it starts; at its first look (step 25) the time is up
    assert main([*args, "--minutes", "0.0001"]) == 0
    out = capsys.readouterr().out
    assert f"bench smoke: cell 1/1 {cell} stopped at step 25 of 40: at this run's pace the rest would take" in out
    assert out.rstrip().endswith("its checkpoint stays (a rerun resumes it)")
    assert not list((root / "results" / "smoke").glob("*.json"))
    assert main([*args, "--list"]) == 0
    assert capsys.readouterr().out.splitlines()[0].split() == ["started", cell, "newest", "checkpoint", "at", "step",
                                                               "25"]
    assert main(args) == 0
    rec = json.loads((root / "results" / "smoke" / f"{cell}.json").read_text())
    assert rec["config"]["steps"] == 40 and rec["steps_this_run"] == 15  # resumed at step 25


def test_an_env_sweep_collects_its_own_demonstrations_and_evaluates_in_their_environment(tmp_path, capsys):
    root = tmp_path / "bench"
    args = ["bench", "--suite", "smoke", "--root", str(root), "--cell", "reach__BridgePolicy__seed0"]
    assert main([*args, "--sweep", "env.camera=corner3"]) == 0
    rec = json.loads((root / "results" / "smoke" / "reach__BridgePolicy__seed0__env.camera=corner3.json").read_text())
    data = root / "data" / "reach_2ep_64pts_camera=corner3.zarr"
    assert rec["dataset"]["path"] == str(data) and rec["sweep"] == {"env.camera": "corner3"}
    assert "env" not in rec["config"] and "camera" not in rec["config"]["eval"]["env"]  # not a training value
    assert load_dataset(data).attrs["env"]["camera"] == "corner3"
    assert [p.name for p in (root / "data").iterdir()] == [data.name]
    # a field the simulator's config lacks is refused, with the cell, before anything is collected
    assert main([*args, "--sweep", "env.arm_in_state=true"]) == 2
    assert "cell reach__BridgePolicy__seed0__env.arm_in_state=True: unknown config key 'arm_in_state' for " \
           "MetaWorldConfig" in capsys.readouterr().err
    assert [p.name for p in (root / "data").iterdir()] == [data.name]


@pytest.mark.slow
def test_cells_run_side_by_side_give_the_records_of_one_at_a_time_and_a_failed_cell_stops_no_other(tmp_path, capsys):
    from safetensors.torch import load_file

    side, alone = tmp_path / "side", tmp_path / "alone"
    cell, tag = "reach__BridgePolicy__seed0", "__policy.horizon=8"
    # two cells in two worker processes: horizon 7 fails at its first step (the smoke U-Net halves the
    # horizon once), horizon 8 runs to the end
    assert main(["bench", "--suite", "smoke", "--root", str(side), "--cell", cell, "--sweep", "policy.horizon=8,7",
                 "--jobs", "2"]) == 2
    err = capsys.readouterr().err
    assert re.search(r"error: bench smoke: 1 cell\(s\) failed; the others are saved(.|\n)*horizon=7:(.|\n)*"
                     r"horizon 7 must be divisible by 2\*\*1", err)
    assert [f.name for f in (side / "results" / "smoke").glob("*.json")] == [f"{cell}{tag}.json"]
    alone.mkdir()
    (alone / "data").symlink_to(side / "data")  # the same demonstrations, not collected again
    assert main(["bench", "--suite", "smoke", "--root", str(alone), "--cell", cell, "--sweep", "policy.horizon=8"]) == 0
    recs = {}
    for root, at_once in ((side, 2), (alone, 1)):
        rec = json.loads((root / "results" / "smoke" / f"{cell}{tag}.json").read_text())
        assert rec["machine"]["cells_at_once"] == at_once and rec["machine"]["threads"] == rec["config"]["threads"]
        recs[root] = rec
        rec["weights"] = load_file(root / "runs" / "smoke" / f"{cell}{tag}" / "policy" / "model.safetensors")
    a, b = recs[side], recs[alone]
    assert a["final_success_rate"] == b["final_success_rate"] and a["evaluations"] == b["evaluations"]
    assert a["weights"].keys() == b["weights"].keys()
    assert all(torch.equal(a["weights"][k], b["weights"][k]) for k in a["weights"])  # bit for bit


def test_a_bad_value_in_a_suite_or_its_sweep_is_refused_before_any_cell_runs(tmp_path, capsys):
    for sweep in ("precision=fp32,fp16", "policy.nfe=0"):
        assert main(["bench", "--suite", "smoke", "--root", str(tmp_path), "--sweep", sweep]) == 2
        assert "must be" in capsys.readouterr().err
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists()


def test_a_bf16_suite_on_a_cpu_without_bf16_units_says_what_it_gains_there(tmp_path, capsys, monkeypatch):
    import bridgepolicy.bf16 as bf16_module

    for native in (False, True):
        monkeypatch.setattr(bf16_module, "cpu_has_bf16", lambda: native)
        for sweep in ("precision=bf16-encoders", "precision=fp32"):  # --minutes 0: the plan is checked, nothing runs
            assert main(["bench", "--suite", "smoke", "--root", str(tmp_path), "--sweep", sweep, "--minutes", "0"]) == 0
            out = capsys.readouterr().out
            warned = "its cells train under bf16 autocast, and this CPU (" in out and "has no bfloat16 units" in out
            assert warned == (not native and sweep.endswith("bf16-encoders")), (native, sweep, out)
            # --list warns alike, below its estimate
            assert main(["bench", "--suite", "smoke", "--root", str(tmp_path), "--sweep", sweep, "--list"]) == 0
            listed = capsys.readouterr().out.splitlines()
            assert listed[-1].startswith("bench smoke: its cells train under bf16 autocast") == warned, listed
    assert not (tmp_path / "runs").exists()


def test_results_from_two_machines_merge_into_one_report(tmp_path):
    a, b = tmp_path / "machine_a", tmp_path / "machine_b"
    assert main(["bench", "--suite", "smoke", "--shard", "0/2", "--root", str(a)]) == 0
    assert main(["bench", "--suite", "smoke", "--shard", "1/2", "--root", str(b)]) == 0
    assert [p.name for p in (a / "results" / "smoke").glob("*.json")] == ["reach__BridgePolicy__seed0.json"]
    assert [p.name for p in (b / "results" / "smoke").glob("*.json")] == ["reach__DP3__seed0.json"]
    out = tmp_path / "results.md"
    dirs = [str(a / "results" / "smoke"), str(b / "results" / "smoke")]
    assert main(["bench-report", "--suite", "smoke", "--results", *dirs, "--out", str(out)]) == 0
    text = out.read_text()
    assert "Cells done: 2 of 2" in text and "| DP3 (final) |" in text and "| BridgePolicy (final) |" in text
    # each machine collected its own demonstrations, bit for bit the same, and the report says which
    fp_a, fp_b = (json.loads(f.read_text())["dataset"]["sha256"]
                  for f in [*(a / "results" / "smoke").glob("*.json"), *(b / "results" / "smoke").glob("*.json")])
    assert fp_a == fp_b and len(fp_a) == 16
    assert f"reach `{fp_a}`" in text
    # results trained on other demonstrations do not merge silently
    f = b / "results" / "smoke" / "reach__DP3__seed0.json"
    rec = json.loads(f.read_text())
    rec["dataset"]["sha256"] = "0" * 16
    f.write_text(json.dumps(rec))
    assert main(["bench-report", "--suite", "smoke", "--results", *dirs, "--out", str(out)]) == 2


def test_a_curve_suite_reports_success_at_every_evaluation_step(tmp_path):
    from bridgepolicy.bench import Suite
    from bridgepolicy.bench_report import write_report

    suite = Suite(name="c", tasks=("reach",), methods=("BridgePolicy", "DP3"), seeds=(0, 1), kind="curve")
    evals = {("BridgePolicy", 0): [0.2, 0.6], ("BridgePolicy", 1): [0.4, 0.8], ("DP3", 0): [0.1, 0.3]}
    finals = {("BridgePolicy", 0): 0.9, ("BridgePolicy", 1): 0.7, ("DP3", 0): 0.5}
    (tmp_path / "res").mkdir()
    for (method, seed), rates in evals.items():
        rec = {"suite": "c", "cell": f"reach__{method}__seed{seed}", "sweep": {}, "task": "reach", "method": method,
               "seed": seed, "config": {"steps": 1500}, "final_success_rate": finals[method, seed],
               "evaluations": [{"step": 500 * (i + 1), "success_rate": r} for i, r in enumerate(rates)]}
        (tmp_path / "res" / f"{rec['cell']}.json").write_text(json.dumps(rec))
    out = write_report(suite, tmp_path / "res", tmp_path / "docs" / "curve.md")
    text = out.read_text()
    assert "| method | step 500 | step 1000 | step 1500 |" in text
    assert "| BridgePolicy | 0.30 | 0.70 | 0.80 |" in text  # means over the two seeds
    assert "| DP3 | 0.10 | 0.30 | 0.50 |" in text
    assert "Cells done: 3 of 4" in text and (tmp_path / "docs" / "img" / "c_steps.png").is_file()
    # a hand-written reading section survives regeneration, once
    out.write_text(out.read_text() + "\n## Reading the curve\n\nhand-written text\n")
    write_report(suite, tmp_path / "res", out)
    assert out.read_text().count("hand-written text") == 1 and "| DP3 | 0.10 | 0.30 | 0.50 |" in out.read_text()


def test_the_difference_interval_matches_newcombes_published_examples():
    from bridgepolicy.bench_report import difference_interval

    # Newcombe (1998), Statistics in Medicine 17:873, Table II, method 10
    for (k1, n1, k2, n2), (lo, hi) in {(56, 70, 48, 80): (0.0524, 0.3339), (9, 10, 3, 10): (0.1705, 0.8090),
                                       (6, 7, 2, 7): (0.0582, 0.8062), (5, 56, 0, 29): (-0.0381, 0.1926)}.items():
        d, a, b = difference_interval(k1, n1, k2, n2)
        assert d == pytest.approx(k1 / n1 - k2 / n2)
        assert (a, b) == (pytest.approx(lo, abs=1e-4), pytest.approx(hi, abs=1e-4))


def test_the_report_gives_group_means_per_seed_and_bridgepolicy_minus_each_baseline(tmp_path):
    from bridgepolicy.bench import Suite
    from bridgepolicy.bench_report import write_report

    suite = Suite(name="t", tasks=("door-open", "dial-turn"), methods=("BridgePolicy", "DP3"), seeds=(0, 1))
    finals = {("BridgePolicy", "door-open", 0): 1.0, ("BridgePolicy", "dial-turn", 0): 0.8,
              ("BridgePolicy", "door-open", 1): 0.9, ("BridgePolicy", "dial-turn", 1): 0.7,
              ("DP3", "door-open", 0): 0.5, ("DP3", "dial-turn", 0): 0.7, ("DP3", "door-open", 1): 0.4}
    (tmp_path / "res").mkdir()
    for (method, task, seed), rate in finals.items():
        rec = {"suite": "t", "cell": f"{task}__{method}__seed{seed}", "sweep": {}, "task": task, "method": method,
               "seed": seed, "config": {"steps": 10, "eval": {"episodes": 20}}, "final_success_rate": rate,
               "best5_success_rate": rate, "evaluations": []}
        if (method, task, seed) == ("BridgePolicy", "door-open", 0):
            rec["evaluations"] = [{"step": 5, "success_rate": 0.6}]
        (tmp_path / "res" / f"{rec['cell']}.json").write_text(json.dumps(rec))
    text = write_report(suite, tmp_path / "res", tmp_path / "results.md").read_text()
    # every cell step by step, seeds side by side; DP3's dial-turn seed 1 is not done
    assert "(success at steps 5, 10; seed 0 / seed 1)" in text
    assert "| door-open | 0.60 -> 1.00 / 0.90 | 0.50 / 0.40 |" in text
    assert "| dial-turn | 0.80 / 0.70 | 0.70 / - |" in text
    # seed 0: (1.0 + 0.8) / 2 = 0.90, seed 1: (0.9 + 0.7) / 2 = 0.80 -> 0.85 ± 0.05 over 2 seeds
    assert "| BridgePolicy (final) | 0.85±0.05 (n=2) | 0.85 |" in text
    # DP3 has both Easy tasks for seed 0 only
    assert "| DP3 (final) | 0.60 (n=1) | 0.60 |" in text
    assert "| BridgePolicy (paper Table 1) | 0.91±0.03 | 0.91 |" in text
    assert "| DP3 (paper, these tasks) | 0.76 | 0.76 |" in text  # (0.86 + 0.66) / 2
    # door-open pooled: 38/40 against 18/40, the interval excludes 0; dial-turn: 30/40 against 14/20 does not
    row = next(line for line in text.splitlines() if line.startswith("| DP3 | "))
    assert row.startswith("| DP3 | **+0.50 [") and "| +0.05 [-0.17, +0.29] |" in row and row.endswith("| 1 / 1 / 0 |")
    # over tasks, with the spread between seeds: DP3 has one seed of dial-turn, too few for an interval
    assert "| DP3 | - |" in text.split("over tasks (final success, with the spread between seeds)")[1]


def test_the_difference_over_tasks_counts_the_spread_between_seeds():
    from scipy import stats

    from bridgepolicy.bench_report import seed_spread_difference

    ours, theirs = [0.9, 0.8, 0.85], [0.5, 0.7, 0.6, 0.45]
    # one task: Welch's two-sample interval
    ref = stats.ttest_ind(ours, theirs, equal_var=False).confidence_interval(0.95)
    d, lo, hi = seed_spread_difference({"a": ours}, {"a": theirs})
    assert (d, lo, hi) == (pytest.approx(0.2875), pytest.approx(ref.low), pytest.approx(ref.high))
    assert (lo, hi) == (pytest.approx(0.1196, abs=1e-4), pytest.approx(0.4554, abs=1e-4))  # df = 4.37
    # a second task where both always succeed halves the difference and its interval
    assert seed_spread_difference({"a": ours, "b": [1.0] * 3}, {"a": theirs, "b": [1.0] * 3}) == pytest.approx(
        (d / 2, lo / 2, hi / 2))
    assert seed_spread_difference({"a": ours, "b": [1.0]}, {"a": theirs, "b": [1.0] * 3}) is None
    assert seed_spread_difference({"a": [1.0, 1.0]}, {"a": [0.5, 0.5]}) == (0.5, 0.5, 0.5)
    # two seeds that disagree: Welch's interval (df 1.03) reaches past what a difference of rates can be
    wide = stats.ttest_ind([1.0, 0.2], [0.0, 0.1], equal_var=False).confidence_interval(0.95)
    assert wide.low < -1 and wide.high > 1
    assert seed_spread_difference({"a": [1.0, 0.2]}, {"a": [0.0, 0.1]}) == (pytest.approx(0.55), -1.0, 1.0)
    with pytest.raises(ValueError, match="same tasks"):
        seed_spread_difference({"a": ours}, {"b": theirs})


def test_a_table_on_tuned_settings_trains_and_reports_its_tuned_cells_not_the_untuned_beside_them(tmp_path):
    from bridgepolicy.bench import Suite, cell_config
    from bridgepolicy.bench_report import write_report
    from bridgepolicy.policies import make_config

    adroit3, cpu8 = get_suite("adroit3"), get_suite("cpu8")
    by_id = {c.id: c for c in cells(adroit3)}
    assert len(by_id) == 54 and "adroit-pen__BridgePolicy__seed2__policy.loss=l2" in by_id
    assert "adroit-pen__BridgePolicy__seed2" not in by_id and "adroit-pen__DP3__seed2" in by_id

    def loss(suite, cell_id):
        config = cell_config(suite, next(c for c in cells(suite) if c.id == cell_id))
        return make_config(config.head, **config.policy).loss

    assert loss(adroit3, "adroit-door__BridgePolicy__seed0__policy.loss=l2") == "l2"
    assert loss(adroit3, "adroit-door__DP3__seed0") == "l2"  # DP3's MSE, as everywhere
    assert loss(cpu8, "door-open__BridgePolicy__seed0") == "l1"  # MetaWorld keeps the library's default
    # the report reads the plan's cells: the untuned cell beside a tuned one (an older default) is left out
    suite = Suite(name="t", tasks=("door-open",), methods=("BridgePolicy", "DP3"), seeds=(0,),
                  tuned={"BridgePolicy": (("policy.loss", "l2"),)}, tuning="BridgePolicy on L2")
    (tmp_path / "res").mkdir()
    for cell_id, method, rate in [("door-open__BridgePolicy__seed0", "BridgePolicy", 0.10),
                                  ("door-open__BridgePolicy__seed0__policy.loss=l2", "BridgePolicy", 0.90),
                                  ("door-open__DP3__seed0", "DP3", 0.50)]:
        rec = {"suite": "t", "cell": cell_id, "sweep": {}, "task": "door-open", "method": method, "seed": 0,
               "config": {"steps": 10, "eval": {"episodes": 20}}, "final_success_rate": rate,
               "best5_success_rate": rate, "evaluations": []}
        (tmp_path / "res" / f"{cell_id}.json").write_text(json.dumps(rec))
    text = write_report(suite, tmp_path / "res", tmp_path / "results.md").read_text()
    assert "Cells done: 2 of 2" in text and "- tuned on these tasks: BridgePolicy on L2;" in text
    assert "| BridgePolicy (final) | 0.90 (n=1) | 0.90 |" in text
