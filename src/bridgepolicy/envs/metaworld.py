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

import atexit
import dataclasses
import weakref
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from bridgepolicy import pointcloud as pcl
from bridgepolicy.configs import Range, validate
from bridgepolicy.envs.rendering import select_backend
from bridgepolicy.envs.tasks import resolve_task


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
    render_depth: bool = False
    hide_sites: bool = True  # goal and target markers are not part of the scene a camera would see
    max_episode_steps: int = 200  # DP3's episode length for MetaWorld

    LIMITS: ClassVar[dict[str, Range]] = {"n_points": Range(1), "max_episode_steps": Range(1)}

    def __post_init__(self) -> None:
        validate(self)
        self.task = resolve_task(self.task)
        if self.fps not in pcl.FPS_METHODS:
            raise ValueError(f"fps must be one of {pcl.FPS_METHODS}, got {self.fps!r}")
        if self.few_points not in ("resample", "error"):
            raise ValueError(f"few_points must be 'resample' or 'error', got {self.few_points!r}")
        if self.n_points < 1 or min(self.image_size) < 1 or self.max_episode_steps < 1:
            raise ValueError("n_points, image_size and max_episode_steps must be positive")
        pcl.crop(np.zeros((0, 3)), self.crop_low, self.crop_high)  # validates the box


STATE_DIM, ACTION_DIM = 9, 4

# Renderers must release their GL contexts before MuJoCo tears EGL down at exit. atexit runs its
# callbacks last-registered first, so this registers once MuJoCo has been imported.
_OPEN_ENVS: "weakref.WeakSet[MetaWorldPointCloudEnv]" = weakref.WeakSet()
_close_registered = False


def _close_open_envs() -> None:
    for env in list(_OPEN_ENVS):
        env.close()


class MetaWorldPointCloudEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, config: MetaWorldConfig | None = None, **overrides: Any):
        self.config = cfg = dataclasses.replace(config or MetaWorldConfig(), **overrides)
        select_backend()
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        self._mujoco = mujoco
        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{cfg.task}-v3-goal-observable"]()
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.env.seed(np.random.SeedSequence().entropy % (2**32))
        model = self.env.model
        try:
            self._cam_id = model.camera(cfg.camera).id
        except KeyError:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"unknown camera {cfg.camera!r}; this scene has {names}") from None
        if cfg.camera_pos is not None:
            model.cam_pos[self._cam_id] = cfg.camera_pos
        H, W = cfg.image_size
        self._renderer = mujoco.Renderer(model, H, W)
        self._scene_option = mujoco.MjvOption()
        if cfg.hide_sites:
            self._scene_option.sitegroup[:] = 0
        self.K = pcl.intrinsics_from_fovy(float(model.cam_fovy[self._cam_id]), H, W)

        C = 6 if cfg.use_color else 3
        spaces = {
            "point_cloud": gym.spaces.Box(-np.inf, np.inf, (cfg.n_points, C), np.float32),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32),
        }
        if cfg.render_image:
            spaces["image"] = gym.spaces.Box(0, 255, (H, W, 3), np.uint8)
        if cfg.render_depth:
            spaces["depth"] = gym.spaces.Box(0, np.inf, (H, W), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.raw_obs: np.ndarray | None = None  # MetaWorld's 39-dim state vector, for the scripted experts
        self._t = 0
        global _close_registered
        if not _close_registered:
            atexit.register(_close_open_envs)
            _close_registered = True
        _OPEN_ENVS.add(self)

    # -- gymnasium ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.seed(int(seed))
        self.raw_obs, info = self.env.reset()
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

    def render(self) -> np.ndarray:
        return self.render_rgb()

    def close(self) -> None:
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None
            self.env.close()

    # -- sensing -------------------------------------------------------------------------------------
    def agent_pos(self) -> np.ndarray:
        e = self.env
        return np.concatenate(
            [e.get_endeff_pos(), e._get_site_pos("rightEndEffector"), e._get_site_pos("leftEndEffector")]
        ).astype(np.float32)

    def gripper_position(self) -> np.ndarray:
        """The point between the finger pads (MetaWorld's tcp_center), world frame."""
        return np.asarray(self.env.tcp_center, dtype=np.float64)

    def render_rgb(self) -> np.ndarray:
        r = self._renderer
        r.update_scene(self.env.data, camera=self._cam_id, scene_option=self._scene_option)
        return r.render().copy()

    def render_depth(self) -> np.ndarray:
        r = self._renderer
        r.enable_depth_rendering()
        try:
            r.update_scene(self.env.data, camera=self._cam_id, scene_option=self._scene_option)
            return r.render().copy()
        finally:
            r.disable_depth_rendering()

    def camera_pose(self) -> np.ndarray:
        """4x4 camera-to-world transform of the rendering camera, read from the simulator."""
        d = self.env.data
        return pcl.pose_matrix(d.cam_xpos[self._cam_id], d.cam_xmat[self._cam_id])

    def full_cloud(self, depth: np.ndarray | None = None) -> np.ndarray:
        """Every pixel unprojected to the world frame, before cropping: (H * W, 3)."""
        depth = self.render_depth() if depth is None else depth
        return pcl.depth_to_points(depth, self.K, self.camera_pose())

    def _observe(self) -> dict[str, np.ndarray]:
        cfg = self.config
        depth = self.render_depth()
        points = self.full_cloud(depth)
        image = self.render_rgb() if (cfg.use_color or cfg.render_image) else None
        if cfg.use_color:
            colors = image.reshape(-1, 3).astype(np.float64) / 255.0
            points, colors = pcl.crop(points, cfg.crop_low, cfg.crop_high, extra=colors)
            points = np.concatenate([points, colors], axis=1)
        else:
            points = pcl.crop(points, cfg.crop_low, cfg.crop_high)
        idx = pcl.farthest_point_sample(points, cfg.n_points, cfg.fps, cfg.few_points)
        obs = {"point_cloud": points[idx].astype(np.float32), "agent_pos": self.agent_pos()}
        if cfg.render_image:
            obs["image"] = image
        if cfg.render_depth:
            obs["depth"] = depth.astype(np.float32)
        return obs


def make_env(task: str = "door-open", **overrides: Any) -> MetaWorldPointCloudEnv:
    return MetaWorldPointCloudEnv(MetaWorldConfig(task=task, **overrides))


def expert_policy(task: str):
    """MetaWorld's scripted expert for ``task``: ``policy.get_action(env.raw_obs) -> (4,)``."""
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[f"{resolve_task(task)}-v3"]()
