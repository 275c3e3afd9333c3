"""Training and evaluation end to end, through the real simulator, at smoke size."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from bridgepolicy.cli import main
from bridgepolicy.data.collect import CollectConfig, collect
from bridgepolicy.data.dataset import load_dataset, write_dataset
from bridgepolicy.envs.metaworld import MetaWorldConfig
from bridgepolicy.evaluate import env_config_for, evaluate, wilson_interval
from bridgepolicy.policies import BridgePolicy
from bridgepolicy.train import (
    PACE_FROM, PACE_STEPS, WouldOverrun, evaluations_left, latest_checkpoint, load_trained, preset,
    seconds_to_finish, train,
)

TINY_POLICY = dict(
    unet=dict(down_dims=[16, 32], step_embed_dim=16),
    encoder=dict(point_hidden=[16, 16], point_out=16, state_out=16),
)
SHORT_EVAL = dict(episodes=2, n_envs=2, env=dict(max_episode_steps=40))


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "reach.zarr"
    collect(CollectConfig(episodes=2, env=MetaWorldConfig(task="reach", n_points=64)), out, progress=False)
    return out


def tiny(demos, out, head="bridge", steps=4, **kw):
    kw["eval"] = {**SHORT_EVAL, **kw.get("eval", {})}
    kw["policy"] = {**TINY_POLICY, **kw.get("policy", {})}
    return preset("cpu", dataset=str(demos), head=head, steps=steps, batch_size=16, out=str(out), progress=False,
                  warmup_steps=1, checkpoint_every=2, **kw)


@pytest.mark.parametrize("head", ["bridge", "diffusion", "flow", "regression"])
def test_every_head_trains_and_is_evaluated_in_the_simulator(demos, tmp_path, head):
    result = train(tiny(demos, tmp_path, head))
    assert result.steps == 4 and np.isfinite(result.history[-1]["loss"])
    # the heads' tensor metrics are read in bulk at log and checkpoint steps: none is left as a tensor
    assert all(type(v) in (int, float) for row in result.history for v in row.values())
    ev = result.final_eval
    assert ev["episodes"] == 2 and [r["seed"] for r in ev["per_episode"]] == [100_000, 100_001]
    assert ev["success_rate"] == sum(r["success"] for r in ev["per_episode"]) / 2
    assert ev["ci95"] == [round(x, 4) for x in wilson_interval(round(2 * ev["success_rate"]), 2)]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == result.summary  # the file is written for people; the code reads the result
    assert summary["head"] == head and summary["final_success_rate"] == ev["success_rate"]
    assert (tmp_path / "eval" / "eval.json").is_file()
    lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["step"] == 4
    assert any((tmp_path / "tensorboard").iterdir())
    policy = load_trained(tmp_path)
    assert policy.name == head and policy.config.n_points == 64


def _online_and_ema(demos, out, **policy):
    result = train(tiny(demos, out, "bridge", steps=6, eval={"final": False}, policy=policy))
    online = torch.load(latest_checkpoint(out) / "training_state.pt", weights_only=True)["model"]
    return online, result.policy.state_dict()


def test_held_out_episodes_give_a_validation_loss_at_every_checkpoint(demos, tmp_path):
    from bridgepolicy.data.dataset import WindowDataset, split_episodes
    from bridgepolicy.train import validation_loss

    config = tiny(demos, tmp_path, "regression", steps=4, val_ratio=0.5, eval={"final": False})
    train(config)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    val = {r["step"]: r["val/loss"] for r in rows if "val/loss" in r}
    assert sorted(val) == [2, 4]  # checkpoint_every = 2
    # the logged value is the online policy's loss on the held-out episode, recomputed from the checkpoint
    policy = load_trained(latest_checkpoint(tmp_path))
    policy.load_state_dict(torch.load(latest_checkpoint(tmp_path) / "training_state.pt", weights_only=True)["model"])
    _, held_out = split_episodes(2, 0.5, config.seed)
    windows = WindowDataset(load_dataset(demos), episodes=held_out, **policy.config.windows)
    assert val[4] == pytest.approx(validation_loss(policy, windows, config, torch.device("cpu")), rel=1e-6)
    assert val[2] != val[4]


def test_gradient_clipping_bounds_the_step_that_adam_sees(demos, tmp_path):
    clip = 1e-3
    result = train(tiny(demos, tmp_path, "regression", steps=1, grad_clip=clip, eval={"final": False}))
    assert result.history[0]["grad_norm"] > clip  # the norm before clipping is logged
    state = torch.load(latest_checkpoint(tmp_path) / "training_state.pt", weights_only=True)["optimizer"]["state"]
    # after one step Adam's first moment is (1 - beta1) times the clipped gradient
    first_moment = torch.sqrt(sum(s["exp_avg"].pow(2).sum() for s in state.values()))
    assert first_moment.item() == pytest.approx((1 - 0.95) * clip, rel=1e-4)


def test_the_ema_policy_covers_every_module_used_at_inference(demos, tmp_path):
    online, ema = _online_and_ema(demos, tmp_path, freeze_aligner_at=1.0)  # aligner trained throughout
    for prefix in ("encoder.", "aligner.", "unet."):
        names = [k for k in online if k.startswith(prefix)]
        assert names and any(not torch.equal(online[k], ema[k]) for k in names), prefix


def test_once_frozen_the_aligner_of_the_ema_policy_is_the_frozen_aligner(demos, tmp_path):
    # the U-Net learns against the frozen aligner's z_obs, so inference must use that same aligner
    online, ema = _online_and_ema(demos, tmp_path, freeze_aligner_at=0.5)
    aligner = [k for k in online if k.startswith("aligner.")]
    assert all(torch.equal(online[k], ema[k]) for k in aligner)
    assert any(not torch.equal(online[k], ema[k]) for k in online if k.startswith("unet."))


def test_a_killed_run_resumes_to_the_same_weights_as_an_uninterrupted_one(demos, tmp_path, monkeypatch):
    steps = 6
    full = train(tiny(demos, tmp_path / "full", steps=steps, eval={"final": False}))
    original = BridgePolicy.on_train_step

    def killed_after_step_3(self, step, total):
        if step == 3:
            raise KeyboardInterrupt  # the checkpoint of step 2 is the last one written
        return original(self, step, total)

    monkeypatch.setattr(BridgePolicy, "on_train_step", killed_after_step_3)
    with pytest.raises(KeyboardInterrupt):
        train(tiny(demos, tmp_path / "killed", steps=steps, eval={"final": False}))
    assert latest_checkpoint(tmp_path / "killed").name == "step_0000002"
    monkeypatch.setattr(BridgePolicy, "on_train_step", original)
    resumed = train(tiny(demos, tmp_path / "killed", steps=steps, eval={"final": False}), resume=True)
    a = load_file(str(tmp_path / "full" / "policy" / "model.safetensors"))
    b = load_file(str(tmp_path / "killed" / "policy" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in full.history]


def test_a_run_that_would_end_after_finish_by_stops_with_its_checkpoint_and_resumes_to_the_same_weights(
        demos, tmp_path):
    import time

    steps, looks_at = 40, PACE_FROM + PACE_STEPS
    full = train(tiny(demos, tmp_path / "full", steps=steps, eval={"final": False}))
    with pytest.raises(WouldOverrun) as stop:  # the time is already up: it stops at its first look
        train(tiny(demos, tmp_path / "late", steps=steps, eval={"final": False}), finish_by=time.time())
    assert (stop.value.step, stop.value.total, looks_at) == (25, 40, 25) and stop.value.needs_seconds > 0
    assert str(stop.value).startswith("stopped at step 25 of 40: at this run's pace the rest would take about ")
    assert latest_checkpoint(tmp_path / "late").name == "step_0000025"  # odd: written as it stopped
    assert not (tmp_path / "late" / "policy").exists()
    resumed = train(tiny(demos, tmp_path / "late", steps=steps, eval={"final": False}), resume=True,
                    finish_by=time.time() + 3600)  # time enough: it runs to the end
    a = load_file(str(tmp_path / "full" / "policy" / "model.safetensors"))
    b = load_file(str(tmp_path / "late" / "policy" / "model.safetensors"))
    assert resumed.steps == steps and all(torch.equal(a[k], b[k]) for k in a)
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in full.history]


def test_train_minutes_stops_a_run_that_would_end_late_with_exit_status_3_and_names_how_to_go_on(
        demos, tmp_path, capsys):
    out = tmp_path / "run"
    tiny_unet = ["--set", "policy.unet.down_dims=[16,32]", "--set", "policy.unet.step_embed_dim=16",
                 "--set", "batch_size=16", "--set", "progress=false"]
    args = ["train", "--dataset", str(demos), "--steps", "30", "--out", str(out), "--no-eval", *tiny_unet]
    assert main([*args, "--minutes", "0"]) == 2
    assert "--minutes must be a positive number of minutes, got 0" in capsys.readouterr().err
    assert main([*args, "--minutes", "1e-6"]) == 3
    printed = capsys.readouterr().out
    assert printed.startswith("train: stopped at step 25 of 30: at this run's pace the rest would take about ")
    assert printed.rstrip().endswith(f"(--minutes 1e-06); its checkpoint is written: continue with --resume "
                                     f"--out {out}")
    assert latest_checkpoint(out).name == "step_0000025"


def test_the_time_a_run_needs_counts_its_steps_and_evaluations_left():
    # cpu8: 2000 steps, an evaluation every 200 and a final one
    assert evaluations_left(0, 2000, 200, final=True) == 10  # steps 200, ..., 1800 and the final
    assert evaluations_left(200, 2000, 200, final=True) == 9
    assert evaluations_left(1999, 2000, 200, final=False) == 0
    assert evaluations_left(25, 40, 0, final=True) == 1
    assert seconds_to_finish(25, 2000, 2.5, 10, None) == 4937.5  # no evaluation timed yet: steps only
    assert seconds_to_finish(200, 2000, 2.5, 9, 60.0) == 4500 + 540


def test_a_resume_survives_a_damaged_latest_pointer_and_its_logs_end_where_its_checkpoint_ends(
        demos, tmp_path, monkeypatch):
    cfg = dict(steps=6, eval={"final": False}, log_every=1)
    full = train(tiny(demos, tmp_path / "full", **cfg))
    original = BridgePolicy.on_train_step

    def killed_after_step_3(self, step, total):
        if step == 3:
            raise KeyboardInterrupt
        return original(self, step, total)

    monkeypatch.setattr(BridgePolicy, "on_train_step", killed_after_step_3)
    with pytest.raises(KeyboardInterrupt):
        train(tiny(demos, tmp_path / "killed", **cfg))
    monkeypatch.setattr(BridgePolicy, "on_train_step", original)
    logged = [json.loads(line)["step"] for line in (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()]
    assert logged == [1, 2, 3]  # step 3 was logged, but the last checkpoint is step 2's
    (tmp_path / "killed" / "checkpoints" / "latest").write_text("step_9999999\n")  # damaged
    with pytest.warns(UserWarning, match="names 'step_9999999': resuming from the newest complete checkpoint, "
                                         "step_0000002") as caught:
        resumed = train(tiny(demos, tmp_path / "killed", **cfg), resume=True)
    assert sum("step_9999999" in str(w.message) for w in caught) == 1  # said once, not once per lookup
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in full.history]
    logged = [json.loads(line)["step"] for line in (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()]
    assert logged == [1, 2, 3, 4, 5, 6]  # no step twice
    (tmp_path / "killed" / "checkpoints" / "latest").unlink()  # missing
    with pytest.warns(UserWarning, match="is missing or unreadable: resuming from .* step_0000006"):
        assert train(tiny(demos, tmp_path / "killed", **cfg), resume=True).steps == 6


def test_a_new_run_refuses_a_folder_that_holds_another_unless_told_to_replace_it(demos, tmp_path):
    train(tiny(demos, tmp_path, steps=4, eval={"final": False}))
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"holds another run \(checkpoints up to step_0000004\); continue it "
                                              r"with resume=True \(--resume\) or replace it"):
        train(tiny(demos, tmp_path, steps=2, eval={"final": False}))
    assert latest_checkpoint(tmp_path).name == "step_0000004"  # nothing was pruned
    train(tiny(demos, tmp_path, steps=2, eval={"final": False}), overwrite=True)
    assert [p.name for p in sorted((tmp_path / "checkpoints").glob("step_*"))] == ["step_0000002"]
    assert (tmp_path / "notes.txt").read_text() == "mine"  # what the library did not write stays
    code = main(["train", "--dataset", str(demos), "--out", str(tmp_path), "--steps", "2", "--no-eval"])
    assert code == 2


def test_a_resume_from_a_damaged_state_file_is_refused_naming_it(demos, tmp_path):
    train(tiny(demos, tmp_path, steps=4, eval={"final": False}))
    state = tmp_path / "checkpoints" / "step_0000004" / "training_state.pt"
    state.write_bytes(state.read_bytes()[:1000])  # cut off by a full disk
    with pytest.raises(ValueError, match=r"step_0000004/training_state.pt cannot be read .*; delete .*step_0000004 "
                                         "to resume from the checkpoint before it"):
        train(tiny(demos, tmp_path, steps=4, eval={"final": False}), resume=True)


def test_a_failure_while_saving_leaves_the_previous_checkpoint_loadable(demos, tmp_path, monkeypatch):
    import bridgepolicy.train as train_mod

    cfg = tiny(demos, tmp_path, steps=4, eval={"final": False})
    original = train_mod.torch.save
    count = {"n": 0}

    def save_then_fail(obj, path, *a, **k):
        count["n"] += 1
        if count["n"] == 2:  # the second checkpoint (step 4) dies halfway through its state file
            Path(path).write_bytes(b"partial")
            raise OSError("disk full")
        return original(obj, path, *a, **k)

    monkeypatch.setattr(train_mod.torch, "save", save_then_fail)
    with pytest.raises(OSError, match="disk full"):
        train(cfg)
    ckpt = latest_checkpoint(tmp_path)
    assert ckpt.name == "step_0000002"
    assert torch.load(ckpt / "training_state.pt", weights_only=True)["step"] == 2
    assert load_trained(ckpt).name == "bridge"
    monkeypatch.undo()
    result = train(cfg, resume=True)  # and the run can go on from it
    assert result.steps == 4


def test_unknown_config_keys_name_the_close_matches(demos, tmp_path):
    with pytest.raises(KeyError, match="did you mean 'batch_size'"):
        preset("cpu", dataset=str(demos), batchsize=8)
    with pytest.raises(KeyError, match="eval.episode.*did you mean 'episodes'"):
        preset("cpu", eval={"episode": 3})
    with pytest.raises(ValueError, match="unknown preset"):
        preset("gpu")


def test_resuming_with_another_head_or_another_shape_of_data_is_refused(demos, tmp_path):
    train(tiny(demos, tmp_path, "bridge", steps=2, eval={"final": False}))
    with pytest.raises(ValueError, match="another config .*head: 'bridge' -> 'diffusion'"):
        train(tiny(demos, tmp_path, "diffusion", steps=4, eval={"final": False}), resume=True)
    d = load_dataset(demos)
    eps = [{**d.episode(i), "state": d.episode(i)["state"][:, :5]} for i in range(2)]  # a 5-dim state
    other = write_dataset(tmp_path / "other.zarr", eps, d.attrs)
    with pytest.raises(ValueError, match="another config .*dataset"):
        train(tiny(other, tmp_path, "bridge", steps=4, eval={"final": False}), resume=True)


def test_a_dataset_whose_action_dimension_differs_from_the_environment_is_refused(demos, tmp_path):
    d = load_dataset(demos)
    eps = [{**d.episode(i), "action": d.episode(i)["action"][:, :3]} for i in range(2)]
    path = write_dataset(tmp_path / "3d.zarr", eps, d.attrs)
    result = train(tiny(path, tmp_path / "run", steps=2, eval={"final": False}))
    with pytest.raises(ValueError, match="acts in 3 dimensions.*reach's action is 4-dim"):
        evaluate(result.policy, env_config_for(d.attrs), episodes=1)


def test_key_value_pairs_parse_as_json_where_they_can_and_a_bare_key_is_refused():
    from bridgepolicy.configs import parse_assignments

    got = parse_assignments(["lr=3e-4", "policy.unet.down_dims=[16,32]", "progress=false", "device=cuda:1",
                             "eval.env.task=reach"])
    assert got == {"lr": 3e-4, "policy": {"unet": {"down_dims": [16, 32]}}, "progress": False, "device": "cuda:1",
                   "eval": {"env": {"task": "reach"}}}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_assignments(["lr"])


def test_in_memory_windows_train_and_must_fit_the_policys_windows(tmp_path):
    from bridgepolicy.data.dataset import InMemoryWindows
    from bridgepolicy.data.synthetic import TwoModeProblem
    from bridgepolicy.smoke import two_mode_config

    problem = TwoModeProblem()
    windows = InMemoryWindows(problem.batch(64, torch.Generator().manual_seed(0)))
    result = train(two_mode_config("regression", problem, 3, 0, tmp_path / "ok", batch_size=16), data=windows)
    assert result.steps == 3 and len(result.history) == 3 and (tmp_path / "ok" / "policy" / "config.json").is_file()
    with pytest.raises(ValueError, match="in-memory windows have"):
        train(two_mode_config("regression", problem, 3, 0, tmp_path / "a", batch_size=16, n_obs_steps=1), data=windows)
    with pytest.raises(ValueError, match="val_ratio needs episodes"):
        config = two_mode_config("regression", problem, 3, 0, tmp_path / "b", batch_size=16)
        train(dataclasses.replace(config, val_ratio=0.5), data=windows)
    with pytest.raises(ValueError, match="missing"):
        InMemoryWindows({k: v for k, v in problem.batch(4).items() if k != "action"})


def test_wilson_interval_is_sound_at_the_extremes():
    assert wilson_interval(0, 20)[0] == 0.0 and 0.1 < wilson_interval(0, 20)[1] < 0.2
    lo, hi = wilson_interval(10, 20)
    assert lo == pytest.approx(0.299, abs=1e-3) and hi == pytest.approx(0.701, abs=1e-3)
    assert wilson_interval(20, 20)[1] == 1.0


def _torchrun(args, nproc, env):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1",
           "--nproc_per_node", str(nproc), "-m", "bridgepolicy.cli", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_two_processes_with_ddp_match_one_process_with_the_same_global_batch(demos, tmp_path):
    """Regression head (no sampling noise), 4 steps of a global batch of 16: 2 x 8 under gloo vs 1 x 16."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    sets = ["--set", "batch_size=16", "--set", "warmup_steps=1", "--set", "progress=false", "--set", "threads=1",
            "--set", "policy.unet.down_dims=[16,32]", "--set", "policy.unet.step_embed_dim=16"]
    common = ["train", "--dataset", str(demos), "--head", "regression", "--steps", "4", "--no-eval", *sets]
    one = _torchrun([*common, "--out", str(tmp_path / "one")], 1, env)
    assert one.returncode == 0, one.stderr[-3000:]
    two = _torchrun([*common, "--out", str(tmp_path / "two")], 2, env)
    assert two.returncode == 0, two.stderr[-3000:]  # includes the check that both ranks hold the same EMA
    a = load_file(str(tmp_path / "one" / "policy" / "model.safetensors"))
    b = load_file(str(tmp_path / "two" / "policy" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a if "normalizer" in k)
    worst = max((a[k] - b[k]).abs().max().item() for k in a)
    assert worst < 1e-5, worst
    s = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert s["processes"] == 2 and s["steps"] == 4


def test_inputs_that_cannot_train_are_refused_before_a_process_group_is_made(demos, tmp_path, monkeypatch):
    import torch.distributed as dist

    train(tiny(demos, tmp_path / "run", steps=2, eval={"final": False}))  # a run folder, made by one process
    # torchrun's world size with no rendezvous behind it: making a group would fail with another error
    monkeypatch.setenv("WORLD_SIZE", "2")
    for name in ("MASTER_ADDR", "MASTER_PORT", "RANK"):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(ValueError, match="batch_size 15 must be divisible by the number of processes 2"):
        train(dataclasses.replace(tiny(demos, tmp_path / "a"), batch_size=15))
    with pytest.raises(ValueError, match="finish_by is for a single process, got 2"):
        train(tiny(demos, tmp_path / "b"), finish_by=1e12)
    with pytest.raises(ValueError, match="fewer than batch_size 4096"):
        train(dataclasses.replace(tiny(demos, tmp_path / "c"), batch_size=4096))
    with pytest.raises(ValueError, match=r"another config \(steps: 2 -> 4\)"):
        train(tiny(demos, tmp_path / "run", steps=4, eval={"final": False}), resume=True)
    assert not dist.is_initialized()


@pytest.mark.slow
def test_the_run_job_writes_a_report_with_curve_success_and_rollouts(tmp_path, capsys):
    from bridgepolicy.cli import main

    args = ["run", "--task", "reach", "--episodes", "2", "--out", str(tmp_path), "--set", "steps=4",
            "--set", "batch_size=16", "--set", "progress=false", "--set", "policy.unet.down_dims=[16,32]",
            "--set", "eval.episodes=2", "--set", "eval.n_envs=2", "--set", "eval.env.max_episode_steps=30"]
    assert main(args) == 0
    assert "success" in capsys.readouterr().out
    report = (tmp_path / "report.md").read_text()
    assert "success rate" in report and "training_curve.png" in report and "rollout_00.gif" in report
    assert (tmp_path / "training_curve.png").stat().st_size > 5_000
    assert len(list((tmp_path / "train" / "eval").glob("rollout_*.gif"))) == 2
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == 4 and summary["task"] == "reach" and summary["final_success_ci95"]
    # a second run reuses the demonstrations and the finished training: no step is trained again
    data_mtime = (tmp_path / "reach.zarr").stat().st_mtime_ns
    assert main(args) == 0
    again = json.loads((tmp_path / "summary.json").read_text())
    assert again["steps"] == 4 and again["steps_this_run"] == 0
    assert (tmp_path / "reach.zarr").stat().st_mtime_ns == data_mtime


def test_evaluation_renders_only_the_frames_the_policy_reads_and_acts_the_same(demos, tmp_path, monkeypatch):
    import bridgepolicy.envs.metaworld as mw

    policy = train(tiny(demos, tmp_path, steps=2, eval={"final": False})).policy
    env_cfg = env_config_for(load_dataset(demos).attrs, {"max_episode_steps": 20})
    original = mw.MetaWorldPointCloudEnv.step
    runs = {}
    for every_frame in (False, True):
        log = runs[every_frame] = {"actions": [], "renders": 0}

        def recording(self, action, observe=True, log=log, every_frame=every_frame):
            log["actions"].append(np.asarray(action).copy())
            log["renders"] += observe or every_frame
            return original(self, action, observe=observe or every_frame)

        monkeypatch.setattr(mw.MetaWorldPointCloudEnv, "step", recording)
        log["eval"] = evaluate(policy, env_cfg, episodes=2, n_envs=2, seed=5, progress=False)
    lazy, full = runs[False], runs[True]
    assert len(lazy["actions"]) == len(full["actions"]) == 40
    assert all(np.array_equal(a, b) for a, b in zip(lazy["actions"], full["actions"]))  # bit for bit
    assert lazy["eval"]["per_episode"] == full["eval"]["per_episode"]
    # 2 observation steps, 4 actions a chunk: of every 4 frames the policy reads the last 2
    assert (lazy["renders"], full["renders"]) == (20, 40)


def test_the_eval_command_evaluates_a_run_in_the_environment_of_its_data(demos, tmp_path, capsys):
    from bridgepolicy.cli import main

    train(tiny(demos, tmp_path / "run", "regression", steps=2, eval={"final": False}))
    out = tmp_path / "eval"
    args = ["eval", str(tmp_path / "run"), "--episodes", "2", "--envs", "2", "--set", "max_episode_steps=20",
            "--gifs", "1", "--out", str(out)]
    assert main(args) == 0
    assert "reach: success" in capsys.readouterr().out  # the task recorded in the run's dataset
    result = json.loads((out / "eval.json").read_text())
    assert result["task"] == "reach" and result["episodes"] == 2 and (out / "rollout_00.gif").is_file()
    assert main(["eval", str(tmp_path / "nothing")]) == 2


def test_resuming_a_folder_trained_with_another_config_is_refused(demos, tmp_path):
    train(tiny(demos, tmp_path, steps=2, eval={"final": False}))
    with pytest.raises(ValueError, match=r"another config \(steps: 2 -> 4\)"):
        train(tiny(demos, tmp_path, steps=4, eval={"final": False}), resume=True)
    # settings that do not change what is trained may differ
    result = train(tiny(demos, tmp_path, steps=2, eval={"final": False}, log_every=1), resume=True)
    assert result.steps == 2


@pytest.mark.parametrize("head,precision", [("bridge", "bf16"), ("diffusion", "bf16"), ("flow", "bf16"),
                                            ("bridge", "bf16-encoders"), ("diffusion", "bf16-encoders")])
def test_bf16_autocast_trains_close_to_fp32_and_keeps_float32_weights(demos, tmp_path, head, precision):
    cfg = dict(steps=3, eval={"final": False}, log_every=1)
    fp32 = train(tiny(demos, tmp_path / "fp32", head, **cfg))
    bf16 = train(tiny(demos, tmp_path / "bf16", head, precision=precision, fused_adamw=True, **cfg))
    first32, first16 = fp32.history[0]["loss"], bf16.history[0]["loss"]
    # same weights, batch and noise at step 1: only the arithmetic differs (bf16 keeps 8 bits of mantissa)
    assert first16 != first32 and first16 == pytest.approx(first32, rel=0.05)
    assert all(np.isfinite(h["loss"]) for h in bf16.history)
    assert {t.dtype for t in bf16.policy.state_dict().values() if t.is_floating_point()} == {torch.float32}
    with pytest.raises(ValueError, match="precision must be one of 'fp32', 'bf16', 'bf16-encoders', got 'fp16'"):
        train(tiny(demos, tmp_path / "fp16", head, precision="fp16", **cfg))


def test_bf16_encoders_runs_the_unet_in_float32_and_the_encoders_in_bf16():
    from bridgepolicy.policies import make_policy

    torch.manual_seed(0)
    p = make_policy("bridge", unet="cpu", n_points=32)
    seen = {}
    modules = {"unet": p.unet, "encoder": p.encoder.point_encoder.point_mlp[0]}  # the per-point MLP's first Linear
    for name, module in modules.items():
        module.register_forward_hook(lambda m, i, out, name=name: seen.__setitem__(name, out.dtype))
    cond = {"point_cloud": torch.randn(4, 2, 32, 3), "state": torch.randn(4, 2, 9)}
    x, t = torch.randn(4, 8, 4), torch.zeros(4, dtype=torch.long)
    for autocast_unet, unet_dtype in ((True, torch.bfloat16), (False, torch.float32)):
        p.unet.autocast = autocast_unet
        with torch.autocast("cpu", dtype=torch.bfloat16):
            p.unet(x, t, p.encoder(cond["point_cloud"], cond["state"]))
        assert seen == {"unet": unet_dtype, "encoder": torch.bfloat16}


def test_a_run_folder_from_before_a_config_field_existed_resumes(demos, tmp_path):
    train(tiny(demos, tmp_path, steps=2, eval={"final": False}))
    saved = json.loads((tmp_path / "train_config.json").read_text())
    del saved["precision"]  # as an older version wrote it: the field then had its default
    (tmp_path / "train_config.json").write_text(json.dumps(saved))
    assert train(tiny(demos, tmp_path, steps=2, eval={"final": False}), resume=True).steps == 2
    with pytest.raises(ValueError, match=r"precision: 'fp32' -> 'bf16'"):
        train(tiny(demos, tmp_path, steps=2, precision="bf16", eval={"final": False}), resume=True)


def test_bf16_on_a_cpu_without_bf16_units_warns_that_it_gains_nothing_there(demos, tmp_path, monkeypatch):
    import warnings

    import bridgepolicy.bf16 as bf16_module

    cfg = dict(steps=1, eval={"final": False})
    monkeypatch.setattr(bf16_module, "cpu_has_bf16", lambda: False)
    warning = r"precision=bf16-encoders on a CPU without bfloat16 units .* no faster than fp32"
    with pytest.warns(UserWarning, match=warning):
        train(tiny(demos, tmp_path / "emulated", precision="bf16-encoders", **cfg))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        train(tiny(demos, tmp_path / "fp32", **cfg))  # float32 is not warned about
        monkeypatch.setattr(bf16_module, "cpu_has_bf16", lambda: True)
        train(tiny(demos, tmp_path / "native", precision="bf16-encoders", **cfg))
