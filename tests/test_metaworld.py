"""MetaWorld v3 with point clouds: geometry, reproducibility, task names and the crop policy."""

import numpy as np
import pytest

from bridgepolicy.envs.metaworld import MetaWorldConfig, MetaWorldPointCloudEnv, expert_policy, make_env
from bridgepolicy.envs.tasks import DIFFICULTY, TASKS, difficulty_of, resolve_task


@pytest.fixture(scope="module")
def env():
    e = make_env("drawer-open")
    yield e
    e.close()


def test_all_fifty_v3_tasks_are_grouped_by_difficulty_and_have_an_expert():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    from metaworld.policies import ENV_POLICY_MAP

    v3 = {k.removesuffix("-v3-goal-observable") for k in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE}
    assert set(TASKS) == v3 and len(TASKS) == 50
    assert {k: len(v) for k, v in DIFFICULTY.items()} == {"easy": 28, "medium": 11, "hard": 6, "very_hard": 5}
    assert all(f"{t}-v3" in ENV_POLICY_MAP for t in TASKS)
    assert difficulty_of("stick-pull") == "very_hard" and difficulty_of("coffee-pull") == "medium"


def test_task_names_resolve_from_short_v3_and_paper_spellings():
    assert resolve_task("drawer-open-v3") == "drawer-open"
    assert resolve_task("hand-pull-side") == "handle-pull-side"  # the paper's spelling
    with pytest.raises(ValueError, match="unknown MetaWorld task 'drawer-opn'; did you mean drawer-open"):
        MetaWorldConfig(task="drawer-opn")


def test_observations_have_the_documented_shapes(env):
    obs, info = env.reset(seed=0)
    assert obs["point_cloud"].shape == (512, 3) and obs["point_cloud"].dtype == np.float32
    assert obs["agent_pos"].shape == (9,) and obs["agent_pos"].dtype == np.float32
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(np.zeros(4))
    assert set(obs) == {"point_cloud", "agent_pos"} and isinstance(info["success"], bool)


def test_the_table_plane_lies_at_table_height_and_the_cloud_touches_the_gripper(env):
    obs, _ = env.reset(seed=1)
    full = env.full_cloud()
    # MetaWorld's table top is the plane z = 0 for |x| < 0.7, 0.2 < y < 1.0
    on_table = full[(np.abs(full[:, 0]) < 0.6) & (full[:, 1] > 0.3) & (full[:, 1] < 0.7) & (full[:, 2] < 0.005)]
    assert len(on_table) > 500
    assert np.abs(on_table[:, 2]).max() < 1e-4  # measured: 2,538 points, all within 2e-7 m of z = 0
    # the cropped cloud has points on the fingers, where the simulator puts them (measured: 1.3 mm from
    # the right finger site, 10.5 mm from the left one, which faces away from the camera), and the
    # open gripper's centre lies 4.5 cm from the nearest point, between the fingers
    cropped = full[np.all((full >= env.config.crop_low) & (full <= env.config.crop_high), axis=1)]
    right, left = obs["agent_pos"][3:6], obs["agent_pos"][6:9]
    assert np.linalg.norm(cropped - right, axis=1).min() < 0.005
    assert np.linalg.norm(cropped - left, axis=1).min() < 0.02
    assert np.linalg.norm(cropped - env.gripper_position(), axis=1).min() < 0.05
    # and the crop removed the table: nothing in the sampled cloud lies on the plane
    assert obs["point_cloud"][:, 2].min() >= env.config.crop_low[2]


def test_the_same_seed_gives_the_same_start_state_and_cloud_and_other_seeds_differ(env):
    a, _ = env.reset(seed=7)
    raw_a = env.raw_obs.copy()
    b, _ = env.reset(seed=7)
    assert np.array_equal(env.raw_obs, raw_a)
    assert np.array_equal(a["point_cloud"], b["point_cloud"]) and np.array_equal(a["agent_pos"], b["agent_pos"])
    c, _ = env.reset(seed=8)
    assert not np.allclose(env.raw_obs[4:7], raw_a[4:7])  # the object starts elsewhere
    assert not np.array_equal(a["point_cloud"], c["point_cloud"])
    # a fresh environment reproduces it too
    other = make_env("drawer-open")
    try:
        d, _ = other.reset(seed=7)
        assert np.array_equal(d["point_cloud"], a["point_cloud"])
    finally:
        other.close()


def test_unseeded_resets_continue_the_sequence_after_a_seed(env):
    env.reset(seed=3)
    first = env.reset()[0]["point_cloud"]
    env.reset(seed=3)
    again = env.reset()[0]["point_cloud"]
    assert np.array_equal(first, again)


def test_the_expert_solves_the_task_within_the_episode(env):
    obs, _ = env.reset(seed=0)
    expert = expert_policy("drawer-open")
    expert.reset(env, 0)
    for t in range(env.config.max_episode_steps):
        obs, _, _, truncated, info = env.step(expert.act(env))
        if info["success"]:
            break
    assert info["success"] and t < 150  # measured: 93 steps for seed 0


def test_an_expert_episode_without_rendering_reports_the_simulator_after_each_step():
    from bridgepolicy.data.collect import expert_success

    env = make_env("pick-place-wall", n_points=256)
    try:
        path = []
        result = expert_success(env, 0, after_step=lambda e: path.append(e.raw_obs[4:7].copy()))
        goal = env.raw_obs[-3:]
    finally:
        env.close()
    # one call per step; the episode ends at its first success, with the object within MetaWorld's 7 cm of the
    # goal, having been carried there from 26 cm away in 96 steps (measured at seed 0)
    assert result["success"] and len(path) == result["steps"] == result["first_success_step"]
    assert np.linalg.norm(path[-1] - goal) <= 0.07 < np.linalg.norm(path[0] - goal)


def test_the_goal_marker_is_in_the_cloud_from_the_first_frame_only_when_sites_are_shown():
    # pick-place-wall's goal is a sphere site of radius 2 cm; the default cloud leaves it out (measured: the
    # nearest point 21 cm from the goal at this seed), a cloud with sites shown has its surface (2.0 cm), at this
    # episode's goal already in the first frame, and every frame after
    def nearest_to_goal(obs, env):
        return float(np.linalg.norm(obs["point_cloud"] - env.env._target_pos, axis=1).min())

    hidden, shown = make_env("pick-place-wall", n_points=256), make_env("pick-place-wall", n_points=256,
                                                                       hide_sites=False)
    try:
        for seed in (100011, 100005):  # the second reset must not draw the first episode's goal
            obs_h, _ = hidden.reset(seed=seed)
            obs_s, _ = shown.reset(seed=seed)
            assert np.allclose(hidden.env._target_pos, shown.env._target_pos)
            assert nearest_to_goal(obs_h, hidden) > 0.1
            assert 0.015 < nearest_to_goal(obs_s, shown) < 0.025
            obs_s, *_ = shown.step(np.zeros(4))
            assert 0.015 < nearest_to_goal(obs_s, shown) < 0.025
    finally:
        hidden.close()
        shown.close()


def test_a_crop_that_keeps_too_few_points_is_resampled_with_a_warning_or_refused():
    tiny = dict(crop_low=(-0.05, 0.55, 0.10), crop_high=(0.05, 0.65, 0.20))  # a 10 cm box around the gripper
    env = make_env("drawer-open", **tiny)
    try:
        with pytest.warns(UserWarning, match="fewer than the 512 requested"):
            obs, _ = env.reset(seed=0)
        assert obs["point_cloud"].shape == (512, 3)
        assert len(np.unique(obs["point_cloud"], axis=0)) < 512
    finally:
        env.close()
    strict = make_env("drawer-open", few_points="error", **tiny)
    try:
        with pytest.raises(ValueError, match="fewer than the 512"):
            strict.reset(seed=0)
    finally:
        strict.close()


def test_colour_images_and_depth_are_optional_observations():
    env = make_env("reach", use_color=True, render_image=True, render_depth=True, n_points=256, image_size=(64, 80))
    try:
        obs, _ = env.reset(seed=0)
        assert obs["point_cloud"].shape == (256, 6)
        assert 0.0 <= obs["point_cloud"][:, 3:].min() and obs["point_cloud"][:, 3:].max() <= 1.0
        assert obs["image"].shape == (64, 80, 3) and obs["image"].dtype == np.uint8
        assert obs["depth"].shape == (64, 80) and obs["depth"].min() > 0
    finally:
        env.close()


def test_bad_config_values_are_refused():
    with pytest.raises(ValueError, match="unknown camera 'front'"):
        MetaWorldPointCloudEnv(MetaWorldConfig(task="reach", camera="front"))
    with pytest.raises(ValueError, match="low < high"):
        MetaWorldConfig(crop_low=(0, 0, 0.5), crop_high=(1, 1, 0.1))
    with pytest.raises(ValueError, match="fps"):
        MetaWorldConfig(fps="random")
