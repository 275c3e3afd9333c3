"""Learning on a synthetic problem whose action distribution has two equally likely modes per observation.

Each head trains a small stack on CPU with ``bridgepolicy.train.train`` (the loop every run uses: AdamW,
cosine warmup, EMA; the returned policy is the EMA one); then 16 chunks are sampled for each of 64
held-out observations.
Modes are base(o) +- d with RMS |d| = 0.6; a sample is "near a mode" within RMS 0.15 of it.
"""

import pytest
import torch

from bridgepolicy.data.synthetic import TwoModeProblem
from bridgepolicy.smoke import mode_coverage, train_two_modes


@pytest.fixture(scope="module")
def trained():
    cache = {}

    def get(head, steps=300):
        if (head, steps) not in cache:
            cache[head, steps] = train_two_modes(head, steps, seed=0)[0]
        return cache[head, steps]

    return get


@pytest.fixture
def coverage(trained):
    return lambda head, steps=300: mode_coverage(trained(head, steps))


@pytest.mark.parametrize("head", ["bridge", "diffusion"])
def test_generative_heads_produce_both_modes_in_equal_proportion(coverage, head):
    # measured after 300 steps: bridge 58.2% + mode, 100% of samples near a mode, RMS 0.010 from it;
    # diffusion 54.3%, 100%, RMS 0.041
    stats = coverage(head)
    assert 0.4 < stats["frac_plus"] < 0.65
    assert stats["frac_near_mode"] > 0.95
    assert stats["rms_to_nearest_mode"] < 0.08
    assert stats["rms_to_mean"] > 0.55  # far from the average of the modes


def test_dp_produces_both_modes_from_images_of_the_state(coverage):
    # DP reads 16 x 16 images of a spot at the state (and the state); measured after 100 steps: 54.0% + mode,
    # 97.2% of samples near a mode, RMS 0.085 from it, 0.617 from the mean
    stats = coverage("dp", 100)
    assert 0.4 < stats["frac_plus"] < 0.65
    assert stats["frac_near_mode"] > 0.9
    assert stats["rms_to_nearest_mode"] < 0.12
    assert stats["rms_to_mean"] > 0.55


def test_vita_maps_each_observation_to_one_chunk_short_of_either_mode(trained):
    """VITA's sampler is deterministic (Euler from z_obs): one chunk per observation, whatever the generator.
    Measured after 300 steps (6 Euler steps, D = 64): 0% of samples near a mode, RMS 0.489 from the nearest and
    0.194 from the mean of the two (regression: 0.592 and 0.019)."""
    policy = trained("vita")
    stats = mode_coverage(policy)
    assert stats["frac_near_mode"] == 0.0
    assert 0.1 < stats["rms_to_mean"] < 0.35
    assert stats["rms_to_nearest_mode"] > 0.4
    obs = TwoModeProblem().observations(8, torch.Generator().manual_seed(3))
    first = policy.predict_action_chunk(obs, torch.Generator().manual_seed(1))
    assert torch.equal(first, policy.predict_action_chunk(obs, torch.Generator().manual_seed(2)))


def test_regression_head_averages_the_modes(coverage):
    # measured after 300 steps: 0% of samples near a mode, RMS 0.019 from the mean of the modes, 0.592 from either
    stats = coverage("regression")
    assert stats["frac_near_mode"] == 0.0
    assert stats["rms_to_mean"] < 0.05
    assert stats["rms_to_nearest_mode"] > 0.55


@pytest.mark.slow
def test_flow_head_splits_the_modes_and_lands_on_them_with_one_step_per_segment(trained):
    """FlowPolicy's recipe (2 segments, 1 NFE) extrapolates the first segment's velocity to t = 1. Its
    trajectories bend towards the modes only late, so the one-step samples split into the two modes in
    equal proportion but stop short of them: measured after 2000 steps, 53.4% + mode, RMS 0.305 from the
    nearest mode and 0.371 from the mean (regression: 0.019). With one step per segment (2 NFE) 68.6% of
    the samples land within RMS 0.15 of a mode, RMS 0.143 from it."""
    policy = trained("flow", 2000)
    one_step = mode_coverage(policy)
    assert 0.4 < one_step["frac_plus"] < 0.65
    assert one_step["rms_to_mean"] > 0.25  # not the average of the modes
    policy.config.nfe = 2
    try:
        two_steps = mode_coverage(policy)
    finally:
        policy.config.nfe = 1
    assert 0.4 < two_steps["frac_plus"] < 0.65
    assert two_steps["frac_near_mode"] > 0.45
    assert two_steps["rms_to_nearest_mode"] < 0.7 * one_step["rms_to_nearest_mode"]
