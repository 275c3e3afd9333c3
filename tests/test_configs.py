"""Config values of the wrong type or range are refused when the config is made: before any data is read or
any folder written, with the key, the value and what is allowed."""

import pytest

from bridgepolicy.cli import main
from bridgepolicy.configs import Range
from bridgepolicy.policies import make_config
from bridgepolicy.train import TrainConfig, preset


@pytest.mark.parametrize("setting,message", [
    ("steps=abc", "steps must be an integer, got 'abc'"),
    ("batch_size=0", "batch_size must be >= 1, got 0"),
    ("batch_size=-3", "batch_size must be >= 1, got -3"),
    ("batch_size=8.5", "batch_size must be an integer, got 8.5"),
    ("lr=abc", "lr must be a number, got 'abc'"),
    ("lr=0", "lr must be > 0, got 0.0"),
    ("checkpoint_every=0", "checkpoint_every must be >= 1, got 0"),
    ("steps=0", "steps must be >= 1, got 0"),
    ("val_ratio=1", "val_ratio must be in [0, 1), got 1.0"),
    ("ema=1", "ema must be true or false, got 1"),
    ("precision=fp16", "precision must be one of 'fp32', 'bf16', 'bf16-encoders', got 'fp16'"),
    ("eval.episodes=0", "eval: episodes must be >= 1, got 0"),
    ("eval.n_envs=abc", "eval: n_envs must be an integer, got 'abc'"),
])
def test_train_refuses_a_bad_value_before_it_reads_the_dataset_or_makes_a_folder(tmp_path, capsys, setting, message):
    out = tmp_path / "run"
    # the dataset does not exist: the value is refused before anything looks for it
    code = main(["train", "--dataset", str(tmp_path / "missing.zarr"), "--out", str(out), "--set", setting])
    assert code == 2
    assert capsys.readouterr().err.strip() == f"bridgepolicy train: error: {message}"
    assert not out.exists()


@pytest.mark.parametrize("args,message", [
    (["collect", "--task", "reach", "--episodes", "0"], "episodes must be >= 1, got 0"),
    (["collect", "--task", "reach", "--max-attempts", "0"], "max_attempts must be >= 1, got 0"),
    (["collect", "--task", "reach", "--n-points", "0"], "n_points must be >= 1, got 0"),
    (["collect", "--task", "reach", "--set", "arm_in_state=true"],
     "unknown config key 'arm_in_state' for MetaWorldConfig (valid: task, camera, camera_pos, image_size, "
     "crop_low, crop_high, n_points, use_color, fps, few_points, render_image, rgb_size, render_depth, hide_sites, "
     "max_episode_steps)"),
    (["collect", "--task", "adroit-hammer", "--set", "arm_in_state=yes"],
     "arm_in_state must be true or false, got 'yes'"),
    (["serve", "CHECKPOINT", "--max-batch", "0"], "max_batch must be >= 1, got 0"),
    (["serve", "CHECKPOINT", "--port", "70000"], "port must be in [0, 65535], got 70000"),
])
def test_other_commands_refuse_a_bad_value_before_they_start(tmp_path, capsys, args, message):
    args = [str(tmp_path / "missing") if a == "CHECKPOINT" else a for a in args]
    if args[0] == "collect":
        args += ["--out", str(tmp_path / "data.zarr")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(f"error: {message}") and not (tmp_path / "data.zarr").exists()


def test_policy_configs_check_their_fields_and_nested_sizes():
    with pytest.raises(ValueError, match="lam must be > 0, got 0.0"):
        make_config("bridge", lam=0)
    with pytest.raises(ValueError, match="num_inference_steps must be >= 1, got 0"):
        make_config("diffusion", num_inference_steps=0)
    with pytest.raises(ValueError, match="unet: kernel_size must be >= 1, got 0"):
        make_config("bridge", unet={"kernel_size": 0})
    with pytest.raises(ValueError, match="horizon must be an integer, got '8'"):
        make_config("flow", horizon="8")
    # an integral float is the integer it names (2e3 on the command line), a number may be given as an int
    config = preset("cpu", steps=2e3, lr=1)
    assert (config.steps, type(config.steps), config.lr, type(config.lr)) == (2000, int, 1.0, float)
    assert TrainConfig(betas=[0.9, 0.99]).betas == (0.9, 0.99)


def test_ranges_say_what_they_allow():
    assert [str(r) for r in (Range(1), Range(0, open_low=True), Range(0, 1, open_high=True), Range(None, 5))] == [
        ">= 1", "> 0", "in [0, 1)", "<= 5"]
    assert 0 not in Range(0, open_low=True) and 1 not in Range(0, 1, open_high=True) and 0.5 in Range(0, 1)
