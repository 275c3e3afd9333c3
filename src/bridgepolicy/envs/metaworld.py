"""MetaWorld v3 with point-cloud observations, rendered headless (gymnasium API).

Observation (a dict):
  * ``point_cloud`` (N, 3) float32, world frame (N, 6 with RGB in [0, 1] if ``use_color``): depth from
    ``mujoco.Renderer`` unprojected with the camera's own intrinsics (fovy) and pose
    (``data.cam_xpos`` / ``cam_xmat``), cropped to a workspace box, farthest-point sampled to N;
  * ``agent_pos`` (9,) float32: hand position, right and left finger sites (DP3's robot state);
  * ``image`` (H, W, 3) uint8 and ``depth`` (H, W) float32 metres, if ``render_image`` / ``render_depth``.
Action: (4,) in [-1, 1]: xyz displacement of the hand and gripper effort.

Reproducibility: MetaWorld v3 ignores ``reset(seed=...)`` for object and goal placement; this wrapper
seeds the task's own generator (``env.seed``) and switches it to seeded sampling, so the same seed
gives the same start state and the same cloud, and ``reset()`` without a seed continues the sequence.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from bridgepolicy.configs import Range, validate
from bridgepolicy.envs.rendering import select_backend
from bridgepolicy.envs.sensing import CameraCloud, check_cloud_config, cloud_spaces
from bridgepolicy.envs.tasks import TASKS, difficulty_of, resolve_task


@dataclass
class MetaWorldConfig:
    task: str = "door-open"
    camera: str = "corner2"
    # Where to put the camera (its parent frame is the world for corner2). The default is DP3's
    # placement of corner2, closer to the table than MetaWorld's (1.3, -0.2, 1.1), so that the
    # cropped scene keeps about 1,800-2,300 of the 16,384 pixels at 128 x 128. None keeps the model's.
    camera_pos: tuple[float, float, float] | None = (0.6, 0.295, 0.8)
    image_size: tuple[int, int] = (128, 128)  # (H, W) of the depth (and RGB) render
    # Workspace box in the world frame: removes the table top (z = 0) and its rim (|x| = 0.7,
    # y = 0.2 and 1.0), the floor and the background; keeps the objects, the gripper and the arm above.
    crop_low: tuple[float, float, float] = (-0.65, 0.25, 0.01)
    crop_high: tuple[float, float, float] = (0.65, 0.96, 0.70)
    n_points: int = 512
    use_color: bool = False
    fps: str = "bucket"  # "bucket" (QuickFPS) or "exact"
    few_points: str = "resample"  # a crop with fewer than n_points: repeat points and warn, or "error"
    render_image: bool = False
    # (H, W) of the `image` (render_image), box-filtered from the render (Diffusion Policy: 84 x 84); None: as rendered
    rgb_size: tuple[int, int] | None = None
    render_depth: bool = False
    hide_sites: bool = True  # goal and target markers are not scene geometry a camera would see (DP3 would draw them)
    max_episode_steps: int = 200  # DP3's episode length for MetaWorld

    LIMITS: ClassVar[dict[str, Range]] = {"n_points": Range(1), "max_episode_steps": Range(1)}
    SUCCESS_RULE: ClassVar[str] = "first"  # an episode ends at its first success

    def __post_init__(self) -> None:
        validate(self)
        self.task = resolve_task(self.task)
        check_cloud_config(self)


STATE_DIM, ACTION_DIM = 9, 4


class MetaWorldPointCloudEnv(CameraCloud, gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, config: MetaWorldConfig | None = None, **overrides: Any):
        self.config = cfg = dataclasses.replace(config or MetaWorldConfig(), **overrides)
        select_backend()
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{cfg.task}-v3-goal-observable"]()
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.env.seed(np.random.SeedSequence().entropy % (2**32))
        model = self.env.model
        if cfg.camera_pos is not None and cfg.camera in [model.camera(i).name for i in range(model.ncam)]:
            model.cam_pos[model.camera(cfg.camera).id] = cfg.camera_pos
        self._open_camera(model)
        self.observation_space = gym.spaces.Dict(cloud_spaces(cfg, STATE_DIM))
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.raw_obs: np.ndarray | None = None  # MetaWorld's 39-dim state vector, for the scripted experts
        self._t = 0

    # -- gymnasium ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.seed(int(seed))
        self.raw_obs, info = self.env.reset()
        if not self.config.hide_sites:
            # MetaWorld moves the goal marker in the model (site_pos) after its last forward pass; without one
            # the first frame draws it where the previous episode's goal was.
            import mujoco

            mujoco.mj_forward(self.env.model, self.env.data)
        self._t = 0
        return self._observe(), {**info, "success": False}

    def step(self, action, observe: bool = True):
        """gymnasium's step; ``observe=False`` skips rendering the observation (most of a step's cost) and
        returns None in its place, for a caller that will not read it."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action contains NaN or inf: {action}")
        self.raw_obs, reward, _, _, info = self.env.step(np.clip(action, -1.0, 1.0))
        self._t += 1
        success = bool(info.get("success", 0.0))
        truncated = self._t >= self.config.max_episode_steps
        return self._observe() if observe else None, float(reward), False, truncated, {**info, "success": success}

    # -- sensing -------------------------------------------------------------------------------------
    def agent_pos(self) -> np.ndarray:
        e = self.env
        return np.concatenate(
            [e.get_endeff_pos(), e._get_site_pos("rightEndEffector"), e._get_site_pos("leftEndEffector")]
        ).astype(np.float32)

    def gripper_position(self) -> np.ndarray:
        """The point between the finger pads (MetaWorld's tcp_center), world frame."""
        return np.asarray(self.env.tcp_center, dtype=np.float64)


def make_env(task: str = "door-open", **overrides: Any) -> MetaWorldPointCloudEnv:
    return MetaWorldPointCloudEnv(MetaWorldConfig(task=task, **overrides))


class ScriptedExpert:
    """MetaWorld's scripted policy for a task, read from the simulator's 39-dim state (``env.raw_obs``)."""

    def __init__(self, task: str):
        from metaworld.policies import ENV_POLICY_MAP

        self.policy = ENV_POLICY_MAP[f"{resolve_task(task)}-v3"]()

    def reset(self, env: MetaWorldPointCloudEnv, seed: int) -> None:
        pass  # the scripted policies keep no state

    def act(self, env: MetaWorldPointCloudEnv) -> np.ndarray:
        with warnings.catch_warnings():
            # The experts warn on every step that their gains saturate; the action is clipped, as they say.
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
            return np.clip(self.policy.get_action(env.raw_obs), -1.0, 1.0).astype(np.float32)


def expert_policy(task: str) -> ScriptedExpert:
    """MetaWorld's scripted expert for ``task``: ``expert.act(env) -> (4,)``."""
    return ScriptedExpert(task)


# -- the registry's interface (envs.registry) --------------------------------------------------------
Config, Env = MetaWorldConfig, MetaWorldPointCloudEnv
TASK_NAMES = TASKS
EXPERT_SOURCE = "MetaWorld v3 scripted expert"


def action_dim(task: str) -> int:
    return ACTION_DIM


def state_dim(config: MetaWorldConfig) -> int:
    return STATE_DIM


def task_group(task: str) -> str:
    return difficulty_of(task)
