"""What every simulated task shares: one fixed camera's depth and RGB, rendered headless, turned into the
policy's point cloud (unprojected with the camera's own intrinsics and pose, cropped in the world frame,
farthest-point sampled).

A simulator's environment class mixes ``CameraCloud`` in, keeps the simulator it wraps as ``self.env`` (with
MuJoCo's ``data`` and a ``close()``), opens its renderer with ``_open_camera`` and gives ``agent_pos``; its
config carries the fields read here
(camera, image_size, crop_low, crop_high, n_points, use_color, fps, few_points, render_image, rgb_size,
render_depth, hide_sites).
"""

from __future__ import annotations

import atexit
import weakref

import numpy as np

from bridgepolicy import pointcloud as pcl

# Renderers must release their GL contexts before MuJoCo tears EGL down at exit. atexit runs its
# callbacks last-registered first, so this registers once MuJoCo has been imported.
_OPEN_ENVS: "weakref.WeakSet" = weakref.WeakSet()
_close_registered = False


def _close_open_envs() -> None:
    for env in list(_OPEN_ENVS):
        env.close()


def check_cloud_config(cfg) -> None:
    """The checks every simulator's config makes of its sensing fields."""
    if cfg.fps not in pcl.FPS_METHODS:
        raise ValueError(f"fps must be one of {pcl.FPS_METHODS}, got {cfg.fps!r}")
    if cfg.few_points not in ("resample", "error"):
        raise ValueError(f"few_points must be 'resample' or 'error', got {cfg.few_points!r}")
    if cfg.n_points < 1 or min(cfg.image_size) < 1 or cfg.max_episode_steps < 1:
        raise ValueError("n_points, image_size and max_episode_steps must be positive")
    if cfg.rgb_size is not None and (len(cfg.rgb_size) != 2 or min(cfg.rgb_size) < 1):
        raise ValueError(f"rgb_size must be (H, W) of positive sizes or None, got {cfg.rgb_size!r}")
    pcl.crop(np.zeros((0, 3)), cfg.crop_low, cfg.crop_high)  # validates the box


def cloud_spaces(cfg, state_dim: int) -> dict:
    import gymnasium as gym

    H, W = cfg.image_size
    C = 6 if cfg.use_color else 3
    rgb_h, rgb_w = cfg.rgb_size or cfg.image_size
    spaces = {
        "point_cloud": gym.spaces.Box(-np.inf, np.inf, (cfg.n_points, C), np.float32),
        "agent_pos": gym.spaces.Box(-np.inf, np.inf, (state_dim,), np.float32),
    }
    if cfg.render_image:
        spaces["image"] = gym.spaces.Box(0, 255, (rgb_h, rgb_w, 3), np.uint8)
    if cfg.render_depth:
        spaces["depth"] = gym.spaces.Box(0, np.inf, (H, W), np.float32)
    return spaces


class CameraCloud:
    """Rendering and the point cloud, for an environment that wraps a MuJoCo simulator as ``self.env``."""

    config: object
    env: object
    _renderer = None

    def _mj_data(self):
        return self.env.data

    def render(self) -> np.ndarray:
        return self.render_rgb()

    def close(self) -> None:
        if self._close_camera():
            self.env.close()

    def _open_camera(self, model) -> None:
        import mujoco

        cfg = self.config
        try:
            self._cam_id = model.camera(cfg.camera).id
        except KeyError:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"unknown camera {cfg.camera!r}; this scene has {names}") from None
        H, W = cfg.image_size
        self._renderer = mujoco.Renderer(model, H, W)
        self._scene_option = mujoco.MjvOption()
        if cfg.hide_sites:
            self._scene_option.sitegroup[:] = 0
        self.K = pcl.intrinsics_from_fovy(float(model.cam_fovy[self._cam_id]), H, W)
        global _close_registered
        if not _close_registered:
            atexit.register(_close_open_envs)
            _close_registered = True
        _OPEN_ENVS.add(self)

    def _close_camera(self) -> bool:
        """Release the renderer; True if it was open."""
        if self._renderer is None:
            return False
        self._renderer.close()
        self._renderer = None
        return True

    def render_rgb(self) -> np.ndarray:
        r = self._renderer
        r.update_scene(self._mj_data(), camera=self._cam_id, scene_option=self._scene_option)
        return r.render().copy()

    def render_depth(self) -> np.ndarray:
        r = self._renderer
        r.enable_depth_rendering()
        try:
            r.update_scene(self._mj_data(), camera=self._cam_id, scene_option=self._scene_option)
            return r.render().copy()
        finally:
            r.disable_depth_rendering()

    def camera_pose(self) -> np.ndarray:
        """4x4 camera-to-world transform of the rendering camera, read from the simulator."""
        d = self._mj_data()
        return pcl.pose_matrix(d.cam_xpos[self._cam_id], d.cam_xmat[self._cam_id])

    def full_cloud(self, depth: np.ndarray | None = None) -> np.ndarray:
        """Every pixel unprojected to the world frame, before cropping: (H * W, 3)."""
        depth = self.render_depth() if depth is None else depth
        return pcl.depth_to_points(depth, self.K, self.camera_pose())

    def agent_pos(self) -> np.ndarray:
        raise NotImplementedError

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
            obs["image"] = resize_rgb(image, cfg.rgb_size) if cfg.rgb_size else image
        if cfg.render_depth:
            obs["depth"] = depth.astype(np.float32)
        return obs


def resize_rgb(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (size[0], size[1], 3) uint8 by area averaging (Pillow's box filter): what a camera of
    that resolution would see, without aliasing."""
    from PIL import Image

    if image.shape[:2] == tuple(size):
        return image
    return np.asarray(Image.fromarray(image).resize((size[1], size[0]), Image.Resampling.BOX))
