"""A real camera's frames to the policy's input: a synthetic scene with known geometry."""

import json
import re

import numpy as np
import pytest
import yaml

from bridgepolicy import pointcloud as pcl
from bridgepolicy.camera import DepthCamera, calibration_from_dict, load_calibration, unpack_zed_rgba
from bridgepolicy.cli import main

H, W, F = 120, 160, 100.0
CX, CY = 79.5, 59.5  # OpenCV: the principal point indexes pixels, here the image's middle
K = [[F, 0, CX], [0, F, CY], [0, 0, 1]]
# An OpenCV camera 1 m above the base origin's (0.5, 0) looking straight down: x_cam = x_base,
# y_cam = -y_base, z_cam (forward) = -z_base.
CAM_TO_BASE = pcl.pose_matrix([0.5, 0.0, 1.0], [[1, 0, 0], [0, -1, 0], [0, 0, -1]])
BOX_LO, BOX_HI, BOX_TOP = np.array([0.45, -0.05]), np.array([0.6, 0.1]), 0.2


def scene_depth():
    """Depth (H, W) in millimetres (uint16) of the table z = 0 with a box on it whose top is at z = 0.2:
    seen from straight above, only the box's top face and the table are visible."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x_ray, y_ray = (u - CX) / F, (v - CY) / F  # camera-frame ray at unit depth
    depth = np.full((H, W), 1.0)
    d_top = 1.0 - BOX_TOP
    bx, by = 0.5 + x_ray * d_top, -y_ray * d_top  # where the ray crosses the plane of the box top
    on_top = (bx >= BOX_LO[0]) & (bx <= BOX_HI[0]) & (by >= BOX_LO[1]) & (by <= BOX_HI[1])
    depth[on_top] = d_top
    depth[0, :10] = 0  # invalid readings, as real sensors report them
    return np.round(depth * 1000).astype(np.uint16), on_top


def calib(**kw):
    base = dict(intrinsics=K, cam_to_base=CAM_TO_BASE.tolist(), depth_scale=0.001, crop_low=[0.0, -0.5, -0.01],
                crop_high=[1.0, 0.5, 0.5], n_points=256)
    return calibration_from_dict({**base, **kw})


def test_a_plane_and_a_box_land_where_they_are_in_the_base_frame():
    depth, on_top = scene_depth()
    camera = DepthCamera(calib())
    base, pixels = camera.base_points(depth=depth)
    assert len(base) == H * W - 10  # the zero readings are dropped
    z = base[:, 2]
    top = np.abs(z - BOX_TOP) < 1e-6
    assert np.all(top | (np.abs(z) < 1e-6))  # every point lies on the table or on the box top
    assert top.sum() == on_top.sum()
    inside = np.all((base[:, :2] >= BOX_LO - 1e-9) & (base[:, :2] <= BOX_HI + 1e-9), axis=1)
    assert np.all(inside[top])  # box-top points lie over the box's footprint
    assert not np.any(inside[~top])  # the table under the box is hidden
    # the principal-point pixel sees the spot straight below the camera
    centre = np.flatnonzero(pixels == 59 * W + 79)
    np.testing.assert_allclose(base[centre[0]], [0.5 - 0.5 / F * 0.8, 0.5 / F * 0.8, BOX_TOP], atol=1e-9)


def test_the_cloud_is_cropped_and_farthest_point_sampled():
    depth, _ = scene_depth()
    cloud = DepthCamera(calib(crop_low=[0.0, -0.5, 0.1])).cloud(depth=depth)  # only the box top is kept
    assert cloud.shape == (256, 3) and cloud.dtype == np.float32
    np.testing.assert_allclose(cloud[:, 2], BOX_TOP, atol=1e-6)
    # FPS spreads the points: they reach the box's corners (within two pixels' footprint)
    assert np.all(np.abs(cloud[:, :2].min(0) - BOX_LO) < 0.02) and np.all(np.abs(cloud[:, :2].max(0) - BOX_HI) < 0.02)


def test_colours_travel_with_their_points():
    depth, on_top = scene_depth()
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[on_top] = (255, 0, 0)
    cloud = DepthCamera(calib()).cloud(depth=depth, colors=rgb)
    assert cloud.shape == (256, 6)
    red = cloud[:, 3] == 1.0
    np.testing.assert_allclose(cloud[red, 2], BOX_TOP, atol=1e-6)
    np.testing.assert_allclose(cloud[~red, 2], 0.0, atol=1e-6)


def test_an_organised_cloud_in_millimetres_matches_the_depth_path():
    depth, _ = scene_depth()
    z = depth.astype(np.float64)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    xyz = np.stack([(u - CX) / F * z, (v - CY) / F * z, z], axis=-1)  # OpenCV camera frame, mm
    xyz[depth == 0] = np.nan
    organised = np.concatenate([xyz, np.zeros((H, W, 1))], axis=-1).astype(np.float32)  # XYZ + packed colour
    camera = DepthCamera(calib(points_scale=0.001))
    a, pa = camera.base_points(depth=depth)
    b, pb = camera.base_points(points=organised)
    assert np.array_equal(pa, pb)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_opengl_and_opencv_calibrations_of_the_same_camera_agree():
    depth, _ = scene_depth()
    gl = CAM_TO_BASE @ np.diag([1.0, -1.0, -1.0, 1.0])
    # OpenGL pixel centres sit at half-integers, so the same camera's cx, cy are half a pixel larger
    k_gl = [[F, 0, CX + 0.5], [0, F, CY + 0.5], [0, 0, 1]]
    a, _ = DepthCamera(calib()).base_points(depth=depth)
    b, _ = DepthCamera(calib(convention="opengl", intrinsics=k_gl, cam_to_base=gl.tolist())).base_points(depth=depth)
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_the_simulators_own_camera_gives_the_simulators_cloud():
    from bridgepolicy.envs.metaworld import make_env

    env = make_env("door-open", n_points=128)
    try:
        obs, _ = env.reset(seed=0)
        depth = env.render_depth()
        c = env.config
        camera = DepthCamera(calibration_from_dict(dict(
            intrinsics=env.K.tolist(), cam_to_base=env.camera_pose().tolist(), convention="opengl",
            depth_range=[0.0, 100.0], crop_low=c.crop_low, crop_high=c.crop_high, n_points=128)))
        np.testing.assert_array_equal(camera.cloud(depth=depth), obs["point_cloud"])
    finally:
        env.close()


def test_calibration_files_in_yaml_and_json(tmp_path):
    inv = np.linalg.inv(CAM_TO_BASE)
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(dict(
        fx=F, fy=F, cx=CX, cy=CY, base_to_cam=inv.tolist(), depth_scale=0.001, serial="ZED2i-123",
        crop_low=[0.0, -0.5, 0.01], crop_high=[1.0, 0.5, 0.5])))
    (tmp_path / "c.json").write_text(json.dumps(dict(intrinsics=K, cam_to_base=CAM_TO_BASE.tolist(), n_points=64,
                                                     crop_low=[0.0, -0.5, 0.01], crop_high=[1.0, 0.5, 0.5])))
    y, j = load_calibration(tmp_path / "c.yaml"), load_calibration(tmp_path / "c.json")
    np.testing.assert_allclose(y.T, CAM_TO_BASE, atol=1e-12)
    np.testing.assert_allclose(y.K, j.K)
    assert y.extra == {"serial": "ZED2i-123"} and j.n_points == 64
    (tmp_path / "bad.yaml").write_text("fx: 1\ncy: [1, 2\n")
    with pytest.raises(ValueError, match=r"bad.yaml is not valid YAML at line 3, column 1"):
        load_calibration(tmp_path / "bad.yaml")
    (tmp_path / "bad.json").write_text('{"fx": 1,}')
    with pytest.raises(ValueError, match=r"bad.json is not valid JSON: Expecting property name enclosed in double "
                                         r"quotes at line 1, column 10"):
        load_calibration(tmp_path / "bad.json")


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(intrinsics=[[F, 0, CX], [0, F, CY]]), "3x3"),
        (dict(intrinsics=[[F, 0, CX, 0], [0, F, CY, 0], [0, 0, 1, 0]]), "3x3"),
        (dict(intrinsics=[[-F, 0, CX], [0, F, CY], [0, 0, 1]]), "fx, fy > 0"),
        (dict(cam_to_base=(CAM_TO_BASE @ np.diag([2.0, 1, 1, 1])).tolist()), "not a rotation"),
        (dict(cam_to_base=(CAM_TO_BASE @ np.diag([-1.0, 1, 1, 1])).tolist()), "not a rotation"),  # a mirror
        (dict(cam_to_base=np.eye(4)[:3].tolist()), "4x4"),
        (dict(cam_to_base=np.vstack([CAM_TO_BASE[:3], [0, 0, 1, 1]]).tolist()), "last row"),
        (dict(convention="ros"), "convention"),
        (dict(crop_low=[1, 0, 0], crop_high=[0, 1, 1]), "low < high"),
        (dict(depth_range=[2.0, 1.0]), "depth_range"),
    ],
)
def test_a_bad_calibration_is_refused_with_a_clear_message(change, message):
    with pytest.raises(ValueError, match=message):
        calib(**change)


def test_frames_of_the_wrong_shape_are_refused():
    camera = DepthCamera(calib())
    with pytest.raises(ValueError, match=r"\(H, W\) image"):
        camera.cloud(depth=np.ones((2, 3, 4)))
    with pytest.raises(ValueError, match="organised cloud"):
        camera.cloud(points=np.ones((10, 3)))
    with pytest.raises(ValueError, match="one of depth"):
        camera.cloud()
    depth, _ = scene_depth()
    with pytest.raises(ValueError, match="colors must be"):
        camera.cloud(depth=depth, colors=np.zeros((H, W + 1, 3), np.uint8))


def test_zed_packed_colours_unpack_to_rgb():
    rgba = np.array([[[10, 20, 30, 255]]], dtype=np.uint8)
    packed = rgba.view(np.float32)[..., 0]
    np.testing.assert_array_equal(unpack_zed_rgba(packed), [[[10, 20, 30]]])


def test_the_cloud_command_writes_the_sampled_cloud_and_a_picture(tmp_path, capsys):
    depth, _ = scene_depth()
    np.save(tmp_path / "depth.npy", depth)
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(dict(intrinsics=K, cam_to_base=CAM_TO_BASE.tolist(),
                                                         depth_scale=0.001, crop_low=[0, -0.5, -0.01],
                                                         crop_high=[1, 0.5, 0.5])))
    rc = main(["cloud", str(tmp_path / "depth.npy"), "--calibration", str(tmp_path / "c.yaml"), "--n-points", "512",
               "--out", str(tmp_path / "cloud.npy"), "--picture", str(tmp_path / "cloud.png")])
    assert rc == 0
    cloud = np.load(tmp_path / "cloud.npy")
    assert cloud.shape == (512, 3)
    assert (tmp_path / "cloud.png").stat().st_size > 10_000
    assert f"{H * W - 10} valid readings -> 512 points" in capsys.readouterr().out


def test_frames_are_read_from_npz_and_16_bit_png(tmp_path):
    from PIL import Image

    from bridgepolicy.camera import read_frame, read_rgb

    depth, _ = scene_depth()
    Image.fromarray(depth).save(tmp_path / "d.png")
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    np.savez(tmp_path / "f.npz", depth=depth, rgb=rgb)
    assert np.array_equal(read_frame(tmp_path / "d.png")["depth"], depth)
    frame = read_frame(tmp_path / "f.npz")
    assert np.array_equal(frame["depth"], depth) and np.array_equal(frame["rgb"], rgb)
    Image.fromarray(rgb).save(tmp_path / "c.png")
    assert np.array_equal(read_rgb(tmp_path / "c.png"), rgb)
    np.savez(tmp_path / "bad.npz", image=rgb)
    with pytest.raises(ValueError, match="needs a 'depth' or a 'points' array"):
        read_frame(tmp_path / "bad.npz")


def test_the_calibration_example_in_the_docs_loads():
    import re
    from pathlib import Path

    text = (Path(__file__).parents[1] / "docs" / "real-robot.md").read_text()
    example = yaml.safe_load(re.search(r"```yaml\n(.*?)```", text, re.S).group(1))
    c = calibration_from_dict(example)
    assert c.n_points == 2048 and c.extra == {"serial": "ZED2i-12345"}
    assert abs(np.linalg.det(c.T[:3, :3]) - 1) < 1e-4


def test_a_frame_with_no_valid_depth_says_so_instead_of_blaming_the_crop_box():
    camera = DepthCamera(calib())
    H, W = 48, 64
    for depth, reason in ((np.zeros((H, W), np.uint16), f"of {H * W} pixels, {H * W} are 0 (no return)"),
                          (np.full((H, W), np.nan), f"{H * W} are NaN or inf"),
                          (np.full((H, W), -1.0), f"{H * W} are negative"),
                          (np.full((H, W), 9000, np.uint16), "lie outside depth_range [0.05, 5] m (the readings span 9 "
                                                             "to 9 m: is depth_scale / points_scale right?)")):
        with pytest.raises(ValueError, match=re.escape(reason)):
            camera.cloud(depth=depth)


def test_a_calibration_without_a_crop_box_or_with_integer_depth_and_no_scale_is_refused():
    base = dict(intrinsics=K, cam_to_base=CAM_TO_BASE.tolist(), crop_low=[0.0, -0.5, -0.01], crop_high=[1.0, 0.5, 0.5])
    for key in ("crop_low", "crop_high"):
        with pytest.raises(ValueError, match=f"missing '{key}': the workspace box in the robot's base frame"):
            calibration_from_dict({k: v for k, v in base.items() if k != key})
    camera = DepthCamera(calibration_from_dict({**base, "n_points": 64}))  # no depth_scale
    depth, _ = scene_depth()
    with pytest.raises(ValueError, match="a uint16 depth image needs depth_scale in the calibration"):
        camera.cloud(depth=depth)
    assert camera.cloud(depth=depth.astype(np.float64) / 1000).shape == (64, 3)  # float depth: metres
