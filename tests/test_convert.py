"""Recorded demonstrations in: each source layout written here, converted, and read back."""

import json

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr

from bridgepolicy.cli import main
from bridgepolicy.data.convert import CloudOptions, ConversionError, convert
from bridgepolicy.data.dataset import DatasetError, load_dataset
from bridgepolicy.train import preset, train

LENGTHS = (7, 5, 9)  # three episodes


def _episodes(n_points=40, channels=6, state_dim=9, action_dim=7, seed=0):
    rng = np.random.default_rng(seed)
    return [
        {
            "point_cloud": rng.uniform(-1, 1, (T, n_points, channels)).astype(np.float32),
            "state": rng.standard_normal((T, state_dim)).astype(np.float32),
            "action": rng.standard_normal((T, action_dim)).astype(np.float32),
        }
        for T in LENGTHS
    ]


def _assert_same(path, episodes, keys=("point_cloud", "state", "action")):
    demos = load_dataset(path)
    assert demos.n_episodes == len(episodes)
    for i, ep in enumerate(episodes):
        got = demos.episode(i)
        for k in keys:
            np.testing.assert_array_equal(got[k], ep[k], err_msg=f"episode {i} {k}")
    return demos


def write_dp3(path, episodes, state_key="state", images=False):
    root = zarr.open_group(path, mode="w", zarr_format=2)
    cat = lambda k: np.concatenate([e[k] for e in episodes])  # noqa: E731
    root.create_array("data/point_cloud", data=cat("point_cloud"), chunks=(4, 40, 6))
    root.create_array(f"data/{state_key}", data=cat("state"))
    root.create_array("data/action", data=cat("action"))
    if images:
        root.create_array("data/img", data=np.zeros((sum(LENGTHS), 8, 8, 3), np.uint8))
    root.create_array("meta/episode_ends", data=np.cumsum(LENGTHS).astype(np.int64))
    root.attrs["robot"] = "franka"


@pytest.mark.parametrize("state_key", ["state", "agent_pos"])
def test_dp3_zarr_round_trip(tmp_path, state_key):
    episodes = _episodes()
    write_dp3(tmp_path / "dp3.zarr", episodes, state_key, images=True)
    report = convert("dp3", tmp_path / "dp3.zarr", tmp_path / "out.zarr", keep_images=True)
    demos = _assert_same(tmp_path / "out.zarr", episodes)
    assert demos.data["img"].shape == (21, 8, 8, 3)
    assert demos.attrs["source"]["format"] == "dp3" and demos.attrs["source_attrs"] == {"robot": "franka"}
    assert (report.episodes, report.steps, report.points_out, report.channels) == (3, 21, 40, 6)


def test_clouds_are_cropped_sampled_and_stripped_of_colour(tmp_path):
    episodes = _episodes()
    write_dp3(tmp_path / "dp3.zarr", episodes)
    options = CloudOptions(n_points=16, xyz_only=True, crop_low=(-1, -1, 0), crop_high=(1, 1, 1))
    report = convert("dp3", tmp_path / "dp3.zarr", tmp_path / "out.zarr", options)
    demos = load_dataset(tmp_path / "out.zarr")
    assert demos.data["point_cloud"].shape == (21, 16, 3) and report.points_in == 40
    kept = [(e["point_cloud"][..., 2] >= 0).sum(axis=1) for e in episodes]
    assert report.few_point_frames == int((np.concatenate(kept) < 16).sum())
    assert demos.data["point_cloud"][..., 2].min() >= 0  # the crop removed the lower half
    # every kept point is one of the source frame's points
    src = np.concatenate([e["point_cloud"] for e in episodes])[..., :3]
    for t in range(21):
        d = np.abs(demos.data["point_cloud"][t][:, None] - src[t][None]).sum(-1).min(1)
        assert d.max() == 0


def test_dp3_store_whose_episode_ends_do_not_fit_is_refused(tmp_path):
    write_dp3(tmp_path / "dp3.zarr", _episodes())
    zarr.open_group(tmp_path / "dp3.zarr", mode="a")["meta/episode_ends"][-1] = 30
    with pytest.raises(ConversionError, match="episode_ends"):
        convert("dp3", tmp_path / "dp3.zarr", tmp_path / "out.zarr")
    assert not (tmp_path / "out.zarr").exists()


def write_robomimic(path, episodes, order=(0, 1, 2)):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift"})
        for name, i in zip(("demo_0", "demo_2", "demo_10"), order):
            ep = episodes[i]
            g = data.create_group(name)
            g.create_dataset("actions", data=ep["action"])
            g.create_dataset("obs/robot0_eef_pos", data=ep["state"][:, :3])
            g.create_dataset("obs/robot0_eef_quat", data=ep["state"][:, 3:7])
            g.create_dataset("obs/robot0_gripper_qpos", data=ep["state"][:, 7:9])
            g.create_dataset("obs/point_cloud", data=ep["point_cloud"])
            g.attrs["num_samples"] = len(ep["action"])
        f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_10"]))


def test_robomimic_hdf5_round_trip_in_demo_order_and_by_mask(tmp_path):
    episodes = _episodes()
    write_robomimic(tmp_path / "demo.hdf5", episodes)
    report = convert("robomimic", tmp_path / "demo.hdf5", tmp_path / "all.zarr")
    demos = _assert_same(tmp_path / "all.zarr", episodes)  # demo_0, demo_2, demo_10: numeric order
    assert demos.attrs["demos"] == ["demo_0", "demo_2", "demo_10"] and json.loads(demos.attrs["env_args"])
    assert report.state_dim == 9
    convert("robomimic", tmp_path / "demo.hdf5", tmp_path / "train.zarr", filter_key="train")
    _assert_same(tmp_path / "train.zarr", [episodes[0], episodes[2]])
    sub = convert("robomimic", tmp_path / "demo.hdf5", tmp_path / "pos.zarr", state_keys=["robot0_eef_pos"])
    assert sub.state_dim == 3


def test_robomimic_errors_name_the_missing_pieces(tmp_path):
    write_robomimic(tmp_path / "demo.hdf5", _episodes())
    with pytest.raises(ConversionError, match=r"lacks \['joint_pos'\]; it holds"):
        convert("robomimic", tmp_path / "demo.hdf5", tmp_path / "o.zarr", state_keys=["joint_pos"])
    with pytest.raises(ConversionError, match=r"no mask/valid; the file's masks are \['train'\]"):
        convert("robomimic", tmp_path / "demo.hdf5", tmp_path / "o.zarr", filter_key="valid")
    (tmp_path / "junk.hdf5").write_bytes(b"not hdf5 at all")
    with pytest.raises(ConversionError, match="not an HDF5 file"):
        convert("robomimic", tmp_path / "junk.hdf5", tmp_path / "o.zarr")


def write_lerobot(root, episodes, version="v3.0", flat_cloud_file=1, drop_frame=None):
    """Episodes 0-1 in file-000 (rows shuffled), episode 2 in file-001; the cloud column nested
    (list of lists) in one file and flat (fixed-size list) in the other."""
    n, c = episodes[0]["point_cloud"].shape[1:]
    features = {
        "observation.state": {"dtype": "float32", "shape": [9], "names": None},
        "action": {"dtype": "float32", "shape": [7], "names": None},
        "observation.point_cloud": {"dtype": "float32", "shape": [n, c], "names": ["points", "channels"]},
        "episode_index": {"dtype": "int64", "shape": [1]},
        "frame_index": {"dtype": "int64", "shape": [1]},
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": version, "fps": 15, "robot_type": "franka", "total_episodes": len(episodes),
        "total_frames": sum(len(e["action"]) for e in episodes), "features": features,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"}))
    for file_index, eps in enumerate(([0, 1], [2])):
        rows = [(e, t) for e in eps for t in range(len(episodes[e]["action"])) if (e, t) != drop_frame]
        rows = [rows[i] for i in np.random.default_rng(file_index).permutation(len(rows))]
        if file_index == flat_cloud_file:
            cloud = pa.array([episodes[e]["point_cloud"][t].reshape(-1) for e, t in rows], pa.list_(pa.float32(), n * c))
        else:
            cloud = pa.array([episodes[e]["point_cloud"][t].tolist() for e, t in rows], pa.list_(pa.list_(pa.float32())))
        table = pa.table({
            "observation.state": pa.array([episodes[e]["state"][t] for e, t in rows], pa.list_(pa.float32())),
            "action": pa.array([episodes[e]["action"][t] for e, t in rows], pa.list_(pa.float32())),
            "observation.point_cloud": cloud,
            "episode_index": pa.array([e for e, _ in rows], pa.int64()),
            "frame_index": pa.array([t for _, t in rows], pa.int64()),
            "timestamp": pa.array([t / 15 for _, t in rows], pa.float32()),
        })
        path = root / "data" / "chunk-000" / f"file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)


def test_lerobot_v3_round_trip(tmp_path):
    episodes = _episodes(n_points=16, channels=3)
    write_lerobot(tmp_path / "ds", episodes)
    report = convert("lerobot", tmp_path / "ds", tmp_path / "out.zarr")
    demos = _assert_same(tmp_path / "out.zarr", episodes)
    assert demos.attrs["fps"] == 15 and demos.attrs["codebase_version"] == "v3.0"
    assert (report.episodes, report.steps, report.points_out, report.channels) == (3, 21, 16, 3)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(version="v1.6"), "codebase_version"),
        (dict(drop_frame=(1, 2)), "info.json says 21 frames"),
    ],
)
def test_lerobot_datasets_that_do_not_fit_are_refused(tmp_path, kwargs, message):
    write_lerobot(tmp_path / "ds", _episodes(n_points=16, channels=3), **kwargs)
    with pytest.raises(ConversionError, match=message):
        convert("lerobot", tmp_path / "ds", tmp_path / "out.zarr")


def test_lerobot_episode_with_a_missing_frame_is_refused(tmp_path):
    write_lerobot(tmp_path / "ds", _episodes(n_points=16, channels=3), drop_frame=(1, 2))
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    info["total_frames"] -= 1
    (tmp_path / "ds/meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ConversionError, match=r"episode 1 has frame_index \[0, 1, 3"):
        convert("lerobot", tmp_path / "ds", tmp_path / "out.zarr")
    with pytest.raises(ConversionError, match=r"no feature 'observation.pcd'"):
        convert("lerobot", tmp_path / "ds", tmp_path / "out.zarr", point_cloud_key="observation.pcd")


def test_convert_command_and_training_on_robot_data_without_a_simulator(tmp_path, capsys):
    write_dp3(tmp_path / "dp3.zarr", _episodes())
    assert main(["convert", "dp3", str(tmp_path / "dp3.zarr"), "--out", str(tmp_path / "o.zarr"),
                 "--n-points", "32", "--xyz-only"]) == 0
    assert "3 episodes, 21 steps; state 9, action 7, 40 -> 32 points x 3 channels" in capsys.readouterr().out
    assert main(["convert", "dp3", str(tmp_path / "dp3.zarr"), "--out", str(tmp_path / "o.zarr")]) == 2
    assert "exists" in capsys.readouterr().err
    config = preset("cpu", dataset=str(tmp_path / "o.zarr"), steps=2, batch_size=4, warmup_steps=1, progress=False,
                    out=str(tmp_path / "run"), policy=dict(unet=dict(down_dims=[16, 32], step_embed_dim=16)))
    result = train(config)
    assert result.steps == 2 and result.final_eval is None
    assert result.policy.config.action_dim == 7 and result.policy.config.n_points == 32
    assert "records no simulator task" in capsys.readouterr().out


def test_a_dp3_source_with_a_missing_chunk_or_a_lerobot_info_that_is_not_json_is_refused_naming_it(tmp_path):
    write_dp3(tmp_path / "dp3.zarr", _episodes())
    (tmp_path / "dp3.zarr" / "data" / "point_cloud" / "1.0.0").unlink()  # an interrupted copy
    with pytest.raises(DatasetError, match=r"data/point_cloud is missing 1 of its 6 chunks \(1.0.0\)"):
        convert("dp3", tmp_path / "dp3.zarr", tmp_path / "out.zarr")
    assert not (tmp_path / "out.zarr").exists()
    write_lerobot(tmp_path / "ds", _episodes(n_points=16, channels=3))
    (tmp_path / "ds" / "meta" / "info.json").write_text('{"codebase_version": "v3.0",}')
    with pytest.raises(ValueError, match=r"ds/meta/info.json is not valid JSON: Expecting property name enclosed in "
                                         r"double quotes at line 1, column 29"):
        convert("lerobot", tmp_path / "ds", tmp_path / "out.zarr")
