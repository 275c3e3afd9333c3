"""The policy interface every head shares: training step, sampling, action queue, checkpoints, errors."""

import json
import warnings

import numpy as np
import pytest
import torch

from bridgepolicy.policies import BridgePolicy, DiffusionPolicy, Policy, load_policy, make_config, make_policy
from conftest import HEADS, make_batch, small_policy

OBS_KEYS = ("observation.state", "observation.point_cloud", "observation.image")


def obs_of(batch):
    return {k: batch[k] for k in OBS_KEYS}


@pytest.mark.parametrize("head", HEADS)
def test_forward_gives_a_finite_loss_whose_gradient_reaches_the_encoder_and_the_heads_networks(head, batch):
    p = small_policy(head)
    loss, metrics = p(batch)
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert metrics["loss"].dim() == 0 and not metrics["loss"].requires_grad  # read without a sync per step
    assert metrics["loss"].item() == pytest.approx(loss.item())
    loss.backward()
    # the U-Net, or for a head without one (VITA) each of its own networks
    own = [p.unet] if p.uses_unet else [m for m in p.children() if m is not p.encoder and p.num_parameters(m)]
    for part in (p.encoder, *own):
        assert any(q.grad is not None and q.grad.abs().sum() > 0 for q in part.parameters()), type(part).__name__


class _Constant(torch.nn.Module):
    """A U-Net that outputs one fixed chunk whatever its input (zeros: the loss is then the norm of
    the target itself)."""

    def __init__(self, chunk):
        super().__init__()
        self.chunk = chunk

    def forward(self, x, t, cond):
        return self.chunk.expand_as(x)


@pytest.mark.parametrize("head", ["diffusion", "regression"])
def test_the_loss_norm_is_the_mean_absolute_or_squared_error_of_the_prediction(head):
    action = torch.tensor([[[0.5, -1.0], [2.0, 0.0]]])  # (B, H, Da) = (1, 2, 2): |a| 3.5, a^2 5.25 over 4
    losses = {}
    for norm in ("l1", "l2"):
        p = make_policy(head, state_dim=3, action_dim=2, horizon=2, n_action_steps=1, loss=norm,
                        **({"prediction_type": "sample"} if head == "diffusion" else {}))
        p.unet = _Constant(torch.zeros(()))
        losses[norm] = p.compute_loss(action, torch.zeros(1, 8), {})[0].item()
    assert losses == {"l1": pytest.approx(0.875), "l2": pytest.approx(1.3125)}
    assert make_config("diffusion").loss == "l2"  # DP3's MSE stays the default
    with pytest.raises(ValueError, match="loss"):
        make_config("diffusion", loss="huber")


def test_the_flow_head_predicting_the_sample_lands_on_it_in_one_step_and_the_exact_chunk_has_zero_loss():
    chunk = torch.tensor([[[0.5, -1.0], [0.25, 0.0]]])
    action = chunk.clone()
    for prediction in ("sample", "velocity"):
        p = make_policy("flow", state_dim=3, action_dim=2, horizon=2, n_action_steps=1, prediction=prediction)
        p.unet = _Constant(chunk)
        out = p.generate(torch.zeros(3, 8), {}, torch.Generator().manual_seed(0))
        noise = torch.randn((3, 2, 2), generator=torch.Generator().manual_seed(0))
        # one Euler step from the noise: x = noise + v(noise, 0), v = (a_hat - noise) / (1 - 0) when the U-Net
        # gives the sample a_hat, v = its output when it gives the velocity
        assert torch.allclose(out, chunk.expand(3, 2, 2) if prediction == "sample" else noise + chunk)
        if prediction == "sample":
            # a U-Net that outputs the demonstrated chunk itself is the exact answer: the consistency loss is 0
            assert p.compute_loss(action, torch.zeros(1, 8), {})[0].item() < 1e-10
    with pytest.raises(ValueError, match="prediction"):
        make_config("flow", prediction="epsilon")


def test_bridge_loss_trains_the_aligner_through_z_obs_and_clip(batch):
    p = small_policy("bridge", alpha=0.0)  # L_DB alone: z_obs is not detached
    loss, metrics = p(batch)
    assert "loss_align" not in metrics
    loss.backward()
    assert any(q.grad is not None and q.grad.abs().sum() > 0 for q in p.aligner.parameters())
    p = small_policy("bridge")
    _, metrics = p(batch)
    m = {k: v.item() for k, v in metrics.items()}
    assert m["loss"] == pytest.approx(m["loss_db"] + 1.0 * m["loss_align"], rel=1e-5)


@pytest.mark.parametrize("head", HEADS)
def test_seeded_forward_pass_is_deterministic_on_cpu(head, batch):
    p = small_policy(head)
    torch.manual_seed(5)
    a, _ = p(batch)
    torch.manual_seed(5)
    b, _ = p(batch)
    assert a.item() == b.item()


@pytest.mark.parametrize("head", HEADS)
def test_save_load_and_a_second_prediction_with_the_same_seed_give_identical_actions(head, batch, tmp_path):
    p = small_policy(head).eval()
    obs = obs_of(batch)
    first = p.predict_action_chunk(obs, torch.Generator().manual_seed(11))
    p.save_pretrained(tmp_path / head)
    assert sorted(f.name for f in (tmp_path / head).iterdir()) == ["config.json", "model.safetensors"]
    assert json.loads((tmp_path / head / "config.json").read_text())["type"] == head
    q = load_policy(tmp_path / head)
    assert type(q) is type(p)
    again = q.predict_action_chunk(obs, torch.Generator().manual_seed(11))
    assert torch.equal(first, again)
    assert first.shape == (4, 8, 4) and torch.isfinite(first).all()


def test_the_normalizer_travels_in_the_checkpoint(tmp_path):
    p = small_policy("regression")
    p.save_pretrained(tmp_path)
    q = load_policy(tmp_path)
    assert torch.equal(q.normalizer.action_min, p.normalizer.action_min)
    assert torch.equal(q.normalizer.point_cloud_max, p.normalizer.point_cloud_max)


def test_checkpoints_contain_no_pickled_objects(tmp_path):
    small_policy("bridge").save_pretrained(tmp_path)
    blob = (tmp_path / "model.safetensors").read_bytes()
    header_len = int.from_bytes(blob[:8], "little")
    header = json.loads(blob[8 : 8 + header_len])  # safetensors: a JSON header, then raw tensor bytes
    assert header["__metadata__"] == {"type": "bridge"}
    assert b"\x80\x04" not in blob[:2]  # not a pickle stream
    json.loads((tmp_path / "config.json").read_text())


def test_loading_a_checkpoint_as_the_wrong_head_is_refused(tmp_path):
    small_policy("bridge").save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="holds a 'bridge' policy, not 'diffusion'"):
        DiffusionPolicy.from_pretrained(tmp_path)
    assert isinstance(BridgePolicy.from_pretrained(tmp_path), BridgePolicy)
    assert isinstance(Policy.from_pretrained(tmp_path), BridgePolicy)


def test_weights_that_do_not_match_their_config_are_refused(tmp_path):
    small_policy("diffusion").save_pretrained(tmp_path)
    cfg = json.loads((tmp_path / "config.json").read_text())
    cfg["unet"]["down_dims"] = [16, 64]
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="does not match its config.json"):
        load_policy(tmp_path)


def test_a_folder_that_is_not_a_checkpoint_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json is missing"):
        load_policy(tmp_path)


def test_unknown_config_key_names_the_close_matches():
    with pytest.raises(KeyError, match="did you mean 'horizon'"):
        make_config("bridge", horizn=8)
    with pytest.raises(KeyError, match="unet.down_dim.*did you mean 'down_dims'"):
        make_config("diffusion", unet={"down_dim": [8, 16]})
    with pytest.raises(ValueError, match="unknown policy head"):
        make_config("bridgee")


def test_unet_presets_by_name():
    assert make_config("bridge", unet="paper").unet.down_dims == (512, 1024, 2048)
    assert make_config("diffusion", unet="simple").unet.n_res_blocks == 1
    with pytest.raises(ValueError, match="preset"):
        make_config("flow", unet="huge")


def test_paper_defaults():
    c = make_config("bridge")
    assert (c.horizon, c.n_obs_steps, c.n_action_steps, c.nfe, c.T, c.alpha) == (8, 2, 4, 10, 100, 1.0)
    assert c.lam == pytest.approx(50 / 255) and c.gamma == 1e7 and c.eps == 0.005 and c.loss == "l1"
    d = make_config("diffusion")
    assert (d.num_train_timesteps, d.num_inference_steps, d.prediction_type) == (100, 10, "sample")
    assert make_config("flow").nfe == 1


@pytest.mark.parametrize("head", ["bridge", "diffusion"])
def test_select_action_queues_n_action_steps_from_the_chunk(head, batch):
    p = small_policy(head).eval()
    obs = obs_of(batch)
    chunk = p.predict_action_chunk(obs, torch.Generator().manual_seed(4))
    p.reset()
    actions = [p.select_action(obs, torch.Generator().manual_seed(4)) for _ in range(4)]
    # executed actions are chunk[:, n_obs_steps - 1 : n_obs_steps - 1 + n_action_steps]
    assert torch.equal(torch.stack(actions, 1), chunk[:, 1:5])
    assert p.queued_actions == 0
    p.select_action(obs)  # a fifth call samples a new chunk
    assert p.queued_actions == 3
    p.reset()
    assert p.queued_actions == 0


def test_select_action_with_single_step_observations_pads_the_history_with_the_first(batch):
    p = small_policy("regression").eval()
    first = {k: v[:, 0] for k, v in obs_of(batch).items()}  # (B, Ds), (B, N, 3)
    a = p.select_action(first)
    stacked = {k: v.unsqueeze(1).repeat(1, 2, *([1] * (v.dim() - 1))) for k, v in first.items()}
    assert torch.equal(a, p.predict_action_chunk(stacked)[:, 1])
    assert a.shape == (4, 4)


def test_select_action_keeps_copies_so_a_reused_camera_buffer_gives_the_same_actions(batch):
    p = small_policy("regression").eval()
    frames = [{k: v[:, i].clone() for k, v in obs_of(batch).items()} for i in range(2)] * 3
    fresh = [p.select_action(f) for f in frames]
    p.reset()
    buffer = {k: torch.empty_like(v) for k, v in frames[0].items()}
    reused = []
    for f in frames:  # one buffer refilled in place each step, as a camera driver does
        for k in buffer:
            buffer[k].copy_(f[k])
        reused.append(p.select_action(buffer))
    assert all(torch.equal(a, b) for a, b in zip(fresh, reused))


def test_a_rejected_frame_is_not_kept_and_a_new_batch_size_needs_reset(batch):
    p = small_policy("regression").eval()
    good = {k: v[:, 0] for k, v in obs_of(batch).items()}
    first = p.select_action(good)
    bad = {**good, "observation.state": torch.full_like(good["observation.state"], float("nan"))}
    for _ in range(2):  # while queued actions are served, a bad frame is still refused on arrival
        with pytest.raises(ValueError, match="NaN or inf"):
            p.select_action(bad)
    p.reset()
    assert torch.equal(p.select_action(good), first)  # the bad frames left nothing behind
    with pytest.raises(ValueError, match="call reset"):
        p.select_action({k: v[:2] for k, v in good.items()})


@pytest.mark.parametrize("head", HEADS)
def test_an_input_far_outside_the_training_range_is_refused_naming_it(head, batch):
    p = small_policy(head).eval()
    obs = {k: v.clone() for k, v in obs_of(batch).items()}
    obs["observation.state"][2, 1, 5] = 1e20  # a sensor glitch, finite
    with pytest.raises(ValueError, match=r"'observation.state' channel 5 is 1e\+20, far outside the training range "
                                         r"\[-?\d"):
        p.predict_action_chunk(obs)
    if "observation.point_cloud" in p.observation_keys:
        obs = {k: v.clone() for k, v in obs_of(batch).items()}
        obs["observation.point_cloud"][0, 0, 7] = torch.tensor([0.0, -3e4, 0.0])
        with pytest.raises(ValueError, match=r"'observation.point_cloud' channel 1 is -30000, far outside"):
            p.select_action(obs)
    # out of range by less than the limit: used as it is
    obs = {k: v.clone() for k, v in obs_of(batch).items()}
    state_max = p.normalizer.state_max.clone()
    obs["observation.state"][0, 1] = state_max * 2 - p.normalizer.state_min  # one training range past the top
    assert torch.isfinite(p.predict_action_chunk(obs)).all()


def test_a_policy_never_returns_nan_actions(batch):
    from bridgepolicy.policies import NonFiniteActionError

    p = small_policy("regression", input_limit=0).eval()  # the input check off: the output check still holds
    with torch.no_grad():
        p.unet.final_conv[1].bias[2] = float("nan")  # damaged weights
    with pytest.raises(NonFiniteActionError, match=r"produced 32 NaN or inf action values from finite inputs"):
        p.predict_action_chunk(obs_of(batch))
    with pytest.raises(ValueError, match="input_limit must be >= 0, got -1.0"):
        make_config("bridge", input_limit=-1.0)


def test_numpy_observations_are_accepted(batch):
    p = small_policy("regression").eval()
    obs = {k: v.numpy().astype(np.float64) for k, v in obs_of(batch).items()}
    assert torch.allclose(p.predict_action_chunk(obs), p.predict_action_chunk(obs_of(batch)), atol=1e-6)


@pytest.mark.parametrize(
    "mutate, error, message",
    [
        (lambda b: b.pop("observation.state"), KeyError, "missing key 'observation.state'"),
        (lambda b: b.pop("action"), KeyError, "missing key 'action'"),
        (lambda b: b.update({"observation.state": torch.zeros(4, 2, 7)}), ValueError, r"state_dim=9.*\(4, 2, 7\)"),
        (lambda b: b.update({"observation.state": torch.zeros(4, 3, 9)}), ValueError, "n_obs_steps=2"),
        (lambda b: b.update({"observation.point_cloud": torch.zeros(4, 2, 64)}), ValueError, "observation.point_cloud"),
        (lambda b: b.update({"action": torch.zeros(4, 6, 4)}), ValueError, r"\(B, horizon, action_dim\) = \(4, 8, 4\)"),
        (lambda b: b["observation.state"].__setitem__((0, 0, 0), float("nan")), ValueError, "1 NaN or inf"),
        (lambda b: b["observation.point_cloud"].__setitem__((1, 1, 3, 2), float("inf")), ValueError, "point_cloud.*NaN or inf"),
        (lambda b: b["action"].__setitem__((0, 0, 0), float("nan")), ValueError, "'action' contains"),
        (lambda b: b.update({"observation.state": [[0.0]]}), TypeError, "torch.Tensor or numpy"),
        (lambda b: b.update({"observation.point_cloud": torch.zeros(4, 2, 80, 3)}), ValueError, "more than the model's n_points=64"),
    ],
)
def test_bad_input_gets_a_clear_error_naming_the_key(batch, mutate, error, message):
    p = small_policy("bridge")
    mutate(batch)
    with pytest.raises(error, match=message):
        p(batch)


def test_a_cloud_with_too_few_points_is_resampled_by_repetition_which_changes_nothing(batch):
    p = small_policy("bridge").eval()
    obs = obs_of(batch)
    full = p.predict_action_chunk(obs, torch.Generator().manual_seed(0))
    few = {**obs, "observation.point_cloud": obs["observation.point_cloud"][:, :, :40]}
    # the first 40 points repeated to 64: exactly what the max-pooled encoders see for the 40-point cloud
    padded = {**obs, "observation.point_cloud": few["observation.point_cloud"][:, :, torch.arange(64) % 40]}
    with pytest.warns(UserWarning, match="40 points, fewer than n_points=64"):
        a = p.predict_action_chunk(few, torch.Generator().manual_seed(0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        p.predict_action_chunk(few, torch.Generator().manual_seed(0))
    assert torch.equal(a, p.predict_action_chunk(padded, torch.Generator().manual_seed(0)))
    assert not torch.equal(a, full)
    strict = small_policy("bridge", few_points="error")
    with pytest.raises(ValueError, match="has 40 points, the model expects n_points=64"):
        strict.predict_action_chunk(few)


def test_a_coloured_cloud_feeds_xyz_only_by_default(batch):
    p = small_policy("regression").eval()
    obs = obs_of(batch)
    rgb = torch.rand(4, 2, 64, 3)
    coloured = {**obs, "observation.point_cloud": torch.cat([obs["observation.point_cloud"], rgb], -1)}
    assert torch.equal(p.predict_action_chunk(coloured), p.predict_action_chunk(obs))


def test_an_unfitted_normalizer_is_reported(batch):
    p = make_policy("regression", n_points=64)
    with pytest.raises(RuntimeError, match="not fitted"):
        p(batch)


def test_normalizer_maps_the_data_range_to_minus_one_one_and_centres_constant_channels():
    p = make_policy("regression", state_dim=2, n_points=64)
    state = torch.stack([torch.linspace(-3, 5, 50), torch.full((50,), 7.0)], -1)
    b = make_batch(B=50, Ds=2)
    p.fit_normalizer({"observation.state": state, "action": b["action"], "observation.point_cloud": b["observation.point_cloud"]})
    n = p.normalizer.normalize("state", state)
    assert n[:, 0].min().item() == pytest.approx(-1) and n[:, 0].max().item() == pytest.approx(1)
    assert torch.all(n[:, 1] == 0)  # range under 1e-4: only centred
    assert torch.allclose(p.normalizer.unnormalize("state", n), state, atol=1e-6)
