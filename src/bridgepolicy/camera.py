"""A real depth camera's frames as the policy's input: points in the robot base frame, cropped, sampled.

    frame (depth image (H, W), or organised cloud (H, W, 3+) in the camera frame)
      -> camera-frame points -> robot base frame (hand-eye extrinsics) -> crop box -> FPS to N (fpsample)

After the unprojection this is the simulator's code path (``bridgepolicy.pointcloud``): the same crop
and the same farthest-point sampler. The calibration lives in one YAML or JSON file (docs/real-robot.md):

    intrinsics: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]    # or fx:, fy:, cx:, cy:
    cam_to_base: 4x4 rows (or base_to_cam:, inverted on load)
    convention: opencv        # camera axes: opencv (x right, y down, z forward) or opengl (y up, z back)
    depth_scale: 0.001        # metres per depth unit (uint16 millimetres); 1.0 for metric float depth
                              # (required for integer depth frames; float depth without it is read as metres)
    points_scale: 0.001       # the same for an organised cloud (the ZED SDK gives millimetres by default)
    depth_range: [0.1, 2.0]   # metres; readings outside (and 0, NaN, inf) are invalid
    crop_low: [x, y, z]       # the workspace box in the base frame, metres (required: no default box fits a
    crop_high: [x, y, z]      # robot's table)
    n_points: 2048
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bridgepolicy import pointcloud as pcl
from bridgepolicy.configs import read_json

CONVENTIONS = ("opencv", "opengl")
# An OpenCV camera frame expressed in the OpenGL one (and back): flip y and z.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class CameraCalibration:
    intrinsics: list[list[float]]
    cam_to_base: list[list[float]]
    convention: str = "opencv"
    depth_scale: float | None = None  # metres per depth unit; None: float depth is metres, integer depth refused
    points_scale: float = 1.0
    depth_range: tuple[float, float] = (0.05, 5.0)
    crop_low: tuple[float, float, float] = (-1.0, -1.0, -0.05)
    crop_high: tuple[float, float, float] = (1.0, 1.0, 1.0)
    n_points: int = 2048
    fps: str = "bucket"
    few_points: str = "resample"
    extra: dict[str, Any] = field(default_factory=dict)  # anything else in the file (camera serial, notes)

    def __post_init__(self) -> None:
        self.K = pcl.check_intrinsics(np.asarray(self.intrinsics, dtype=np.float64))
        self.T = pcl.check_rigid(np.asarray(self.cam_to_base, dtype=np.float64), "cam_to_base")
        if self.convention not in CONVENTIONS:
            raise ValueError(f"convention must be one of {CONVENTIONS}, got {self.convention!r}")
        lo, hi = self.depth_range
        if not 0 <= lo < hi:
            raise ValueError(f"depth_range must be [min, max] metres with 0 <= min < max, got {list(self.depth_range)}")
        if (self.depth_scale is not None and self.depth_scale <= 0) or self.points_scale <= 0:
            raise ValueError("depth_scale and points_scale must be positive (metres per unit)")
        pcl.crop(np.zeros((0, 3)), self.crop_low, self.crop_high)  # validates the box
        if self.n_points < 1:
            raise ValueError(f"n_points must be positive, got {self.n_points}")
        if self.fps not in pcl.FPS_METHODS:
            raise ValueError(f"fps must be one of {pcl.FPS_METHODS}, got {self.fps!r}")

    @property
    def cam_to_base_gl(self) -> np.ndarray:
        """The extrinsics for camera coordinates in the OpenGL convention that ``pointcloud`` uses."""
        return self.T @ _CV_TO_GL if self.convention == "opencv" else self.T

    @property
    def pixel_center(self) -> float:
        # OpenCV calibrations put pixel centres on integer coordinates; MuJoCo/OpenGL at half-integers.
        return 0.0 if self.convention == "opencv" else 0.5


def load_calibration(path: str | os.PathLike, **overrides: Any) -> CameraCalibration:
    """Read a calibration file (.yaml, .yml or .json); ``overrides`` replace its values."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            raw = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            where = getattr(e, "problem_mark", None)
            at = f" at line {where.line + 1}, column {where.column + 1}" if where else ""
            raise ValueError(f"{path} is not valid YAML{at}: {getattr(e, 'problem', None) or e}") from None
    elif path.suffix.lower() == ".json":
        raw = read_json(path)
    else:
        raise ValueError(f"{path}: calibration must be a .yaml, .yml or .json file")
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a mapping of calibration fields, got {type(raw).__name__}")
    raw = {**raw, **overrides}
    return calibration_from_dict(raw, source=str(path))


def calibration_from_dict(raw: dict[str, Any], source: str = "calibration") -> CameraCalibration:
    raw = dict(raw)
    if "intrinsics" not in raw and all(k in raw for k in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = (float(raw.pop(k)) for k in ("fx", "fy", "cx", "cy"))
        raw["intrinsics"] = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    if "base_to_cam" in raw:
        if "cam_to_base" in raw:
            raise ValueError(f"{source}: give cam_to_base or base_to_cam, not both")
        raw["cam_to_base"] = np.linalg.inv(pcl.check_rigid(raw.pop("base_to_cam"), "base_to_cam")).tolist()
    for key in ("intrinsics", "cam_to_base"):
        if key not in raw:
            raise ValueError(f"{source}: missing {key!r} (see docs/real-robot.md for the file's format)")
    for key in ("crop_low", "crop_high"):
        if key not in raw:
            raise ValueError(f"{source}: missing {key!r}: the workspace box in the robot's base frame, in metres, "
                             "whose floor sits just above the table (no default box fits a real workspace; see "
                             "docs/real-robot.md)")
    known = {f.name for f in dataclasses.fields(CameraCalibration)} - {"extra"}
    extra = {k: raw.pop(k) for k in list(raw) if k not in known}
    for key in ("depth_range", "crop_low", "crop_high"):
        if key in raw:
            raw[key] = tuple(float(v) for v in raw[key])
    try:
        return CameraCalibration(**raw, extra=extra)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{source}: {e}") from None


class DepthCamera:
    """Frames of one calibrated camera -> the policy's point cloud (n_points, 3), or (n_points, 6) with
    colours in [0, 1]. The per-pixel rays are computed once per image size."""

    def __init__(self, calibration: CameraCalibration):
        self.calibration = calibration
        self._rays: dict[tuple[int, int], np.ndarray] = {}

    def _rays_for(self, height: int, width: int) -> np.ndarray:
        if (height, width) not in self._rays:
            self._rays[(height, width)] = pcl.pixel_rays(self.calibration.K, height, width, self.calibration.pixel_center)
        return self._rays[(height, width)]

    def base_points(self, depth: np.ndarray | None = None, points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Every valid reading in the base frame: (M, 3) points and the (M,) flat pixel indices they came from."""
        c = self.calibration
        if (depth is None) == (points is None):
            raise ValueError("give one of depth (H, W) or points (H, W, 3+), not both or neither")
        if depth is not None:
            depth = np.asarray(depth)
            if depth.ndim != 2:
                raise ValueError(f"depth must be an (H, W) image, got shape {depth.shape}")
            if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
                raise TypeError(f"depth must hold numbers, got dtype {depth.dtype}")
            scale = c.depth_scale
            if scale is None:
                if not np.issubdtype(depth.dtype, np.floating):
                    raise ValueError(f"a {depth.dtype} depth image needs depth_scale in the calibration (metres per "
                                     "unit: 0.001 for millimetres, as most depth cameras give)")
                scale = 1.0  # float depth: metres
            z = depth.reshape(-1).astype(np.float64) * scale
            valid = np.flatnonzero(np.isfinite(z) & (z >= c.depth_range[0]) & (z <= c.depth_range[1]) & (z > 0))
            if not len(valid):
                raise ValueError(f"the depth image holds no valid reading: {_depth_census(z, c.depth_range)}")
            cam = self._rays_for(*depth.shape)[valid] * z[valid, None]  # OpenGL camera frame
            return pcl.transform_points(cam, c.cam_to_base_gl, "cam_to_base"), valid
        points = np.asarray(points)
        if points.ndim != 3 or points.shape[-1] < 3:
            raise ValueError(f"an organised cloud must be (H, W, 3 or more), got shape {points.shape}")
        xyz = points[..., :3].reshape(-1, 3).astype(np.float64) * c.points_scale
        dist = np.linalg.norm(xyz, axis=1)
        with np.errstate(invalid="ignore"):
            valid = np.flatnonzero(np.isfinite(xyz).all(axis=1) & (dist >= c.depth_range[0]) & (dist <= c.depth_range[1]))
        if not len(valid):
            dist[~np.isfinite(xyz).all(axis=1)] = np.nan
            raise ValueError(f"the organised cloud holds no valid point: {_depth_census(dist, c.depth_range)}")
        return pcl.transform_points(xyz[valid], c.T, "cam_to_base"), valid

    def cloud(self, depth: np.ndarray | None = None, points: np.ndarray | None = None,
              colors: np.ndarray | None = None) -> np.ndarray:
        """The policy's input: (n_points, 3) float32 in the base frame, or (n_points, 6) with ``colors``
        (an (H, W, 3) uint8 RGB image registered to the depth)."""
        c = self.calibration
        base, pixels = self.base_points(depth, points)
        if colors is not None:
            colors = np.asarray(colors)
            H, W = (depth if depth is not None else np.asarray(points)).shape[:2]
            if colors.shape[:2] != (H, W) or colors.ndim != 3 or colors.shape[2] < 3:
                raise ValueError(f"colors must be an (H={H}, W={W}, 3) RGB image, got shape {colors.shape}")
            rgb = colors[..., :3].reshape(-1, 3)[pixels].astype(np.float64) / 255.0
            base, rgb = pcl.crop(base, c.crop_low, c.crop_high, extra=rgb)
            base = np.concatenate([base, rgb], axis=1)
        else:
            base = pcl.crop(base, c.crop_low, c.crop_high)
        idx = pcl.farthest_point_sample(base, c.n_points, c.fps, c.few_points)
        return base[idx].astype(np.float32)


def _depth_census(z: np.ndarray, depth_range: tuple[float, float]) -> str:
    """What the readings of a frame with no valid one were, in words (z in metres, one per pixel)."""
    finite = np.isfinite(z)
    with np.errstate(invalid="ignore"):
        counts = {"are 0 (no return)": int(np.sum(z == 0)), "are NaN or inf": int(np.sum(~finite)),
                  "are negative": int(np.sum(z < 0)),
                  f"lie outside depth_range [{depth_range[0]:g}, {depth_range[1]:g}] m": int(
                      np.sum(finite & (z > 0) & ((z < depth_range[0]) | (z > depth_range[1]))))}
    parts = [f"{n} {what}" for what, n in counts.items() if n]
    hint = ""
    if counts[f"lie outside depth_range [{depth_range[0]:g}, {depth_range[1]:g}] m"]:
        lo, hi = float(np.nanmin(np.where(z > 0, z, np.nan))), float(np.nanmax(z[finite]))
        hint = f" (the readings span {lo:.4g} to {hi:.4g} m: is depth_scale / points_scale right?)"
    return f"of {len(z)} pixels, " + ", ".join(parts) + hint


def unpack_zed_rgba(packed: np.ndarray) -> np.ndarray:
    """The ZED SDK's XYZRGBA cloud packs colour into the 4th float's bytes: (H, W) float32 -> (H, W, 3) uint8."""
    packed = np.ascontiguousarray(packed, dtype=np.float32)
    return packed.view(np.uint8).reshape(*packed.shape, 4)[..., :3]


def read_frame(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A frame saved to disk: .npy (depth (H, W) or organised cloud (H, W, 3+)), .npz (keys depth or
    points, optional rgb), or a 16-bit .png depth image."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"frame file {path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        a = np.load(path, allow_pickle=False)
        return {"depth": a} if a.ndim == 2 else {"points": a}
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in ("depth", "points", "rgb") if k in z}
        if "depth" not in out and "points" not in out:
            raise ValueError(f"{path}: an .npz frame needs a 'depth' or a 'points' array, has {sorted(z.files)}")
        return out
    if suffix == ".png":
        from PIL import Image

        with Image.open(path) as im:
            return {"depth": np.asarray(im)}
    raise ValueError(f"{path}: expected a .npy, .npz or 16-bit .png frame")


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """A colour image registered to the depth: .npy (H, W, 3) uint8 or any image file PIL reads."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"colour image {path} does not exist")
    if path.suffix.lower() == ".npy":
        rgb = np.load(path, allow_pickle=False)
    else:
        from PIL import Image

        with Image.open(path) as im:
            rgb = np.asarray(im.convert("RGB"))
    if rgb.ndim != 3 or rgb.shape[2] < 3 or rgb.dtype != np.uint8:
        raise ValueError(f"{path}: a colour image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    return rgb[..., :3]
