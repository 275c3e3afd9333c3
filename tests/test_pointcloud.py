"""Camera geometry: unprojection, crop and farthest-point sampling, on scenes with known answers."""

import numpy as np
import pytest

from bridgepolicy import pointcloud as pcl


def look_down_camera(height=1.0):
    """A camera at (0, 0, height) looking straight down (-z world), image up = world +y."""
    return pcl.pose_matrix([0.0, 0.0, height], np.eye(3))


def test_a_depth_image_of_a_plane_unprojects_onto_the_plane():
    K = pcl.intrinsics_from_fovy(60.0, 48, 64)
    depth = np.full((48, 64), 0.8)  # the floor z = 0.2 seen from z = 1.0
    pts = pcl.depth_to_points(depth, K, look_down_camera(1.0))
    assert pts.shape == (48 * 64, 3)
    assert np.allclose(pts[:, 2], 0.2)
    # the half-width of the view at distance d is d * tan(fovx / 2) = d * (W / 2) / f
    f = K[0, 0]
    assert pts[:, 0].max() == pytest.approx(0.8 * (63.5 - 32) / f)
    # image rows grow downwards: the top row sees +y
    assert pts[0, 1] > 0 > pts[-1, 1]


def test_a_box_on_a_plane_lands_where_it_stands_in_a_rotated_and_shifted_frame():
    K = pcl.intrinsics_from_fovy(45.0, 40, 40)
    depth = np.full((40, 40), 1.0)
    depth[15:25, 15:25] = 0.7  # a box top 0.3 above the plane, under the optical axis
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T = pcl.pose_matrix([0.5, -0.2, 1.0], R)  # camera 1 m above a plane at z = 0, yawed by 0.3 rad
    pts = pcl.depth_to_points(depth, K, T).reshape(40, 40, 3)
    assert np.allclose(pts[15:25, 15:25, 2], 0.3)
    box = pts[15:25, 15:25].reshape(-1, 3)
    assert np.allclose(box[:, :2].mean(0), [0.5, -0.2], atol=1e-9)  # centred under the camera
    assert np.allclose(pts[0, 0, 2], 0.0)


def test_skewed_intrinsics_are_inverted_exactly():
    K = np.array([[100.0, 3.0, 30.0], [0.0, 90.0, 20.0], [0.0, 0.0, 1.0]])
    depth = np.random.default_rng(0).uniform(0.5, 2.0, (40, 60))
    cam = pcl.depth_to_points(depth, K, np.eye(4))
    # reproject with the computer-vision convention (x right, y down, z forward)
    X, Y, Z = cam[:, 0], -cam[:, 1], -cam[:, 2]
    uv = (K @ np.stack([X / Z, Y / Z, np.ones_like(Z)]))[:2].T
    u, v = np.meshgrid(np.arange(60) + 0.5, np.arange(40) + 0.5)
    assert np.allclose(uv, np.stack([u.ravel(), v.ravel()], 1), atol=1e-9)


@pytest.mark.parametrize(
    "K, message",
    [(np.eye(4), "3x3"), (np.array([[0.0, 0, 1], [0, 1, 1], [0, 0, 1]]), "fx, fy > 0"), (np.ones((3, 3)), r"\[0, 0, 1\]")],
)
def test_bad_intrinsics_are_refused(K, message):
    with pytest.raises(ValueError, match=message):
        pcl.depth_to_points(np.ones((4, 4)), K, np.eye(4))


@pytest.mark.parametrize(
    "T, message",
    [
        (np.eye(3), "4x4"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "not a rotation"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "not a rotation"),  # a reflection
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), "last row"),
    ],
)
def test_non_rigid_extrinsics_are_refused(T, message):
    with pytest.raises(ValueError, match=message):
        pcl.depth_to_points(np.ones((4, 4)), pcl.intrinsics_from_fovy(45, 4, 4), T)


def test_crop_keeps_the_box_and_filters_colours_alongside():
    pts = np.array([[0, 0, 0], [1, 1, 1], [0.5, 0.5, 0.5], [2, 0, 0]], dtype=float)
    rgb = np.arange(12.0).reshape(4, 3)
    kept, kept_rgb = pcl.crop(pts, (0.1, 0.1, 0.1), (1.0, 1.0, 1.0), extra=rgb)
    assert kept.tolist() == [[1, 1, 1], [0.5, 0.5, 0.5]]
    assert kept_rgb.tolist() == [[3, 4, 5], [6, 7, 8]]
    with pytest.raises(ValueError, match="low < high"):
        pcl.crop(pts, (0, 0, 1), (1, 1, 0))


@pytest.mark.parametrize("method", ["bucket", "exact"])
def test_farthest_point_sampling_is_deterministic_and_spreads_points(method):
    rng = np.random.default_rng(0)
    # a dense blob and four far corners: FPS must pick the corners early
    pts = np.concatenate([rng.normal(0, 0.01, (2000, 3)), [[1, 1, 1], [-1, 1, 1], [1, -1, 1], [1, 1, -1]]])
    a = pcl.farthest_point_sample(pts, 16, method)
    assert np.array_equal(a, pcl.farthest_point_sample(pts, 16, method))
    assert len(set(a.tolist())) == 16
    assert {2000, 2001, 2002, 2003} <= set(a.tolist())


def test_too_few_points_are_repeated_with_a_warning_or_refused():
    pts = np.random.default_rng(0).normal(size=(5, 3))
    with pytest.warns(UserWarning, match="5 points, fewer than the 12 requested"):
        idx = pcl.farthest_point_sample(pts, 12)
    assert idx.tolist() == [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 1]
    with pytest.raises(ValueError, match="fewer than the 12"):
        pcl.farthest_point_sample(pts, 12, on_few="error")
    with pytest.raises(ValueError, match="kept no points"):
        pcl.farthest_point_sample(np.zeros((0, 3)), 12)


@pytest.mark.parametrize("m", [3, 40, 127, 129])
def test_bucket_sampling_works_on_clouds_smaller_than_its_tree(m):
    pts = np.random.default_rng(0).uniform(size=(m, 3))
    idx = pcl.farthest_point_sample(pts, m - 1, "bucket")
    assert len(np.unique(idx)) == m - 1
