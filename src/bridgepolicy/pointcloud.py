"""Point-cloud geometry shared by the simulators and the real-robot camera path (numpy only).

depth image + pinhole intrinsics + camera pose -> points in the world frame -> crop to a workspace box
-> farthest-point sampling to a fixed count.

Camera convention: OpenGL / MuJoCo, the camera looks along its -z axis with +y up and +x right; a pixel
(u, v) counts columns from the left and rows from the top. ``cam_to_world`` maps camera coordinates to
the world (or robot base) frame.
"""

from __future__ import annotations

import warnings

import fpsample
import numpy as np

FPS_METHODS = ("bucket", "exact")


def intrinsics_from_fovy(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """3x3 pinhole matrix of a camera with vertical field of view fovy and square pixels (MuJoCo's model)."""
    f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def pose_matrix(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """4x4 rigid transform from a 3-vector and a 3x3 rotation (camera -> world)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(position, dtype=np.float64).reshape(3)
    return T


def check_intrinsics(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics must be a 3x3 matrix, got shape {K.shape}")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise ValueError(f"intrinsics must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    return K


def check_rigid(T: np.ndarray, name: str = "extrinsics") -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0):
        raise ValueError(f"{name}: the rotation block is not a rotation (R R^T != I or det(R) <= 0)")
    return T


def pixel_rays(K: np.ndarray, height: int, width: int, pixel_center: float = 0.5) -> np.ndarray:
    """Camera-frame points at unit depth for every pixel, (H * W, 3), in the OpenGL convention (z = -1).

    ``pixel_center`` is where a pixel's centre lies relative to its integer index: 0.5 for MuJoCo's
    renderer (cx = W / 2 is the image's middle), 0.0 for OpenCV-calibrated cameras (cx indexes a pixel).
    """
    K = check_intrinsics(K)
    u, v = np.meshgrid(np.arange(width) + pixel_center, np.arange(height) + pixel_center)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, -y, -np.ones_like(x)], axis=-1).reshape(-1, 3)


def depth_to_points(depth: np.ndarray, K: np.ndarray, cam_to_world: np.ndarray, pixel_center: float = 0.5) -> np.ndarray:
    """Unproject a metric depth image (H, W) (distance along the optical axis) to world points (H*W, 3).

    Rows grow downwards, so camera y = -(v - cy) / fy; see ``pixel_rays`` for ``pixel_center``.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {depth.shape}")
    rays = pixel_rays(K, *depth.shape, pixel_center=pixel_center)
    return transform_points(rays * depth.reshape(-1, 1), cam_to_world, "cam_to_world")


def transform_points(points: np.ndarray, T: np.ndarray, name: str = "transform") -> np.ndarray:
    """Apply a 4x4 rigid transform to (M, 3) points."""
    T = check_rigid(T, name)
    return points @ T[:3, :3].T + T[:3, 3]


def crop(points: np.ndarray, low, high, extra: np.ndarray | None = None):
    """Keep the points inside the axis-aligned box [low, high] (on xyz); ``extra`` rows (e.g. colours)
    are filtered alongside. Returns points, or (points, extra)."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if low.shape != (3,) or high.shape != (3,) or np.any(low >= high):
        raise ValueError(f"crop box must be two xyz corners with low < high, got low={low.tolist()}, high={high.tolist()}")
    keep = np.all((points[:, :3] >= low) & (points[:, :3] <= high), axis=1)
    return points[keep] if extra is None else (points[keep], extra[keep])


def farthest_point_sample(points: np.ndarray, n: int, method: str = "bucket", on_few: str = "resample") -> np.ndarray:
    """Indices of n points by farthest-point sampling (fpsample), deterministic (starts at index 0).

    ``method``: "bucket" (QuickFPS with a KD-tree, about 10x faster) or "exact". With fewer than n
    points, ``on_few="resample"`` repeats the cloud's points cyclically (max-pooled encoders are blind
    to repeats) and warns; ``on_few="error"`` raises.
    """
    m = len(points)
    if m == 0:
        raise ValueError("cannot sample from an empty point cloud: the crop box kept no points")
    if m < n:
        if on_few == "error":
            raise ValueError(f"the cropped cloud has {m} points, fewer than the {n} requested")
        warnings.warn(
            f"the cropped cloud has {m} points, fewer than the {n} requested: repeating points to {n}",
            stacklevel=2,
        )
        return np.arange(n) % m
    if m == n:
        return np.arange(n)
    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    if method == "bucket":
        h = min(7, int(np.log2(m)))  # the KD-tree's height; its buckets (2**h) may not outnumber the points
        return np.asarray(fpsample.bucket_fps_kdline_sampling(xyz, n, h=h, start_idx=0), dtype=np.int64)
    if method == "exact":
        return np.asarray(fpsample.fps_sampling(xyz, n, start_idx=0), dtype=np.int64)
    raise ValueError(f"unknown FPS method {method!r}; expected one of {FPS_METHODS}")
