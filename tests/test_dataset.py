"""Datasets: collecting experts, the zarr layout of DP3, training windows, and broken stores."""

import json
import warnings

import numpy as np
import pytest
import torch
import zarr

from bridgepolicy.cli import main
from bridgepolicy.data.collect import CollectConfig, collect
from bridgepolicy.data.dataset import DatasetError, WindowDataset, load_dataset, split_episodes, write_dataset
from bridgepolicy.envs.metaworld import MetaWorldConfig


def toy_episodes(lengths=(5, 3), N=16):
    eps, t0 = [], 0
    for L in lengths:
        steps = np.arange(t0, t0 + L, dtype=np.float32)
        eps.append({
            "point_cloud": np.broadcast_to(steps[:, None, None], (L, N, 3)).copy(),
            "state": np.repeat(steps[:, None], 9, 1),
            "action": np.repeat(steps[:, None], 4, 1),
        })
        t0 += L
    return eps


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "reach.zarr"
    episodes, report = collect(CollectConfig(episodes=2, env=MetaWorldConfig(task="reach", n_points=128)), out, progress=False)
    return out, episodes, report


def test_collected_demonstrations_round_trip_through_the_zarr_store(collected):
    out, episodes, report = collected
    assert len(report.kept_seeds) == 2 and report.kept_seeds[0] == 0  # the expert solves reach from seed 0
    demos = load_dataset(out)
    assert demos.n_episodes == 2
    assert demos.episode_ends.tolist() == np.cumsum([len(e["action"]) for e in episodes]).tolist()
    for i, ep in enumerate(episodes):
        got = demos.episode(i)
        for k in ("point_cloud", "state", "action"):
            assert np.array_equal(got[k], ep[k]), k
    assert demos.data["point_cloud"].shape[1:] == (128, 3)
    attrs = demos.attrs
    assert attrs["task"] == "reach" and attrs["env"]["n_points"] == 128 and attrs["env"]["camera"] == "corner2"
    assert attrs["env"]["crop_low"] == [-0.65, 0.25, 0.01] and attrs["seeds"] == report.kept_seeds
    assert {"metaworld", "mujoco", "zarr"} <= set(attrs["versions"])
    # the on-disk format is zarr v2, as DP3-era code reads it
    assert json.loads((out / ".zgroup").read_text())["zarr_format"] == 2
    assert (out / "data" / "point_cloud" / ".zarray").is_file()


def test_the_fingerprint_names_the_demonstrations_not_the_store(tmp_path):
    a = write_dataset(tmp_path / "a.zarr", toy_episodes(), attrs={"task": "x"})
    b = write_dataset(tmp_path / "b.zarr", toy_episodes(), attrs={"task": "y"})
    fp = load_dataset(a).fingerprint()
    assert len(fp) == 16 and load_dataset(b).fingerprint() == fp  # attributes do not count
    changed = toy_episodes()
    changed[1]["action"][0, 0] += 1e-6
    assert load_dataset(write_dataset(tmp_path / "c.zarr", changed)).fingerprint() != fp
    # the same steps cut into other episodes are other demonstrations
    assert load_dataset(write_dataset(tmp_path / "d.zarr", toy_episodes((4, 4)))).fingerprint() != fp


def test_every_kept_episode_ends_in_success_and_actions_are_in_range(collected):
    _, episodes, _ = collected
    for ep in episodes:
        assert np.abs(ep["action"]).max() <= 1.0
        assert len(ep["action"]) < 200


def test_windows_pad_episode_edges_by_repeating_the_edge_frame(tmp_path):
    path = write_dataset(tmp_path / "toy.zarr", toy_episodes((5, 3)))
    ds = WindowDataset(load_dataset(path), horizon=4, n_obs_steps=2, n_action_steps=2)
    # per episode: starts from -(To - 1) to L - H + (Na - 1): 5 -> 4 windows... L=5: -1..2 (4), L=3: -1..0 (2)
    assert len(ds) == 6
    first = ds[0]
    assert first["observation.state"][:, 0].tolist() == [0, 0]  # padded before the start
    assert first["action"][:, 0].tolist() == [0, 0, 1, 2]
    last_of_first = ds[3]
    assert last_of_first["action"][:, 0].tolist() == [2, 3, 4, 4]  # padded after the end
    second = ds[4]
    assert second["action"][:, 0].tolist() == [5, 5, 6, 7]  # never crosses into another episode
    assert ds[5]["action"][:, 0].tolist() == [5, 6, 7, 7]
    assert second["observation.point_cloud"].shape == (2, 16, 3) and second["action"].dtype == torch.float32


def test_episode_split_and_normalizer_stats_use_the_split_only(tmp_path):
    path = write_dataset(tmp_path / "toy.zarr", toy_episodes((5, 3, 4, 6)))
    train, val = split_episodes(4, val_ratio=0.25, seed=0)
    assert len(train) == 3 and len(val) == 1 and not set(train) & set(val)
    ds = WindowDataset(load_dataset(path), episodes=train)
    stats = ds.normalizer_stats()
    demos = load_dataset(path)
    rows = np.concatenate([np.arange(demos.episode_slice(e).start, demos.episode_slice(e).stop) for e in train])
    assert np.array_equal(stats["action"], demos.data["action"][rows])
    # the clouds: their exact min and max per channel, then their points (few here: all of them)
    points = demos.data["point_cloud"][rows].reshape(-1, 3)
    assert np.array_equal(stats["observation.point_cloud"][:2], [points.min(0), points.max(0)])
    assert np.array_equal(stats["observation.point_cloud"][2:], points)
    with pytest.raises(ValueError, match="val_ratio"):
        split_episodes(4, val_ratio=1.0)


def test_a_store_built_by_hand_in_dp3s_exact_layout_loads(tmp_path):
    """DP3 (zarr 2.x) writes data/{point_cloud,state,action,img,depth} and meta/episode_ends."""
    path = tmp_path / "dp3.zarr"
    root = zarr.open_group(path, mode="w", zarr_format=2)
    T, ends = 12, np.array([7, 12], dtype=np.int64)
    rng = np.random.default_rng(0)
    root.create_array("data/point_cloud", data=rng.normal(size=(T, 32, 6)).astype(np.float32), chunks=(100, 32, 6))
    root.create_array("data/state", data=rng.normal(size=(T, 9)).astype(np.float32), chunks=(100, 9))
    root.create_array("data/action", data=rng.normal(size=(T, 4)).astype(np.float32), chunks=(100, 4))
    root.create_array("data/img", data=rng.integers(0, 255, (T, 8, 8, 3), dtype=np.uint8), chunks=(100, 8, 8, 3))
    root.create_array("data/depth", data=rng.random((T, 8, 8)).astype(np.float32), chunks=(100, 8, 8))
    root.create_array("meta/episode_ends", data=ends, chunks=(2,))
    demos = load_dataset(path)
    assert set(demos.data) == {"point_cloud", "state", "action", "img", "depth"}
    assert demos.n_episodes == 2 and demos.episode(1)["state"].shape == (5, 9)
    item = WindowDataset(demos)[0]
    assert item["observation.point_cloud"].shape == (2, 32, 6)


def test_a_path_that_is_not_a_dataset_is_reported(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nothing.zarr")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match="not a zarr dataset"):
        load_dataset(tmp_path / "notes.txt")
    root = zarr.open_group(tmp_path / "other.zarr", mode="w", zarr_format=2)
    root.create_array("data/action", data=np.zeros((3, 4), np.float32))
    with pytest.raises(DatasetError, match="missing data/point_cloud, data/state, meta/episode_ends"):
        load_dataset(tmp_path / "other.zarr")


@pytest.mark.parametrize(
    "ends, message",
    [
        ([5, 3], "strictly increasing"),
        ([0, 8], "positive and strictly increasing"),
        ([5, 9], "ends at 9 but the data hold 8 steps .past the data"),
        ([5, 7], "steps after the last episode"),
    ],
)
def test_inconsistent_episode_ends_are_reported(tmp_path, ends, message):
    path = write_dataset(tmp_path / "toy.zarr", toy_episodes((5, 3)))
    root = zarr.open_group(path, mode="r+")
    root.create_array("meta/episode_ends", data=np.array(ends, dtype=np.int64), overwrite=True)
    with pytest.raises(DatasetError, match=message):
        load_dataset(path)


def test_a_truncated_store_is_reported(tmp_path):
    path = write_dataset(tmp_path / "toy.zarr", toy_episodes((5, 3)))
    for chunk in (path / "data" / "action").iterdir():
        if not chunk.name.startswith("."):
            chunk.write_bytes(chunk.read_bytes()[:5])  # cut the compressed chunk short
    with pytest.raises(DatasetError, match="truncated"):
        load_dataset(path)


class FailsMidWrite:
    """An array-like that breaks when its data is read, as a full disk would midway through a write."""

    def __init__(self, length):
        self.length = length

    def __len__(self):
        return self.length

    def __array__(self, *args, **kwargs):
        raise OSError("disk full")


def test_writing_never_replaces_a_dataset_with_a_partial_one(tmp_path):
    path = write_dataset(tmp_path / "toy.zarr", toy_episodes((5, 3)))
    with pytest.raises(FileExistsError, match="overwrite"):
        write_dataset(path, toy_episodes((2,)))
    bad = toy_episodes((4,))
    bad[0]["state"] = bad[0]["state"][:2]
    with pytest.raises(ValueError, match="not 4 steps long"):
        write_dataset(path, bad, overwrite=True)
    failing = toy_episodes((2, 2))
    for ep in failing:
        ep["depth"] = FailsMidWrite(2)  # written after point_cloud, state and action
    with pytest.raises(OSError, match="disk full"):
        write_dataset(path, failing, overwrite=True)
    assert load_dataset(path).episode_ends.tolist() == [5, 8]  # the old dataset, intact
    assert [p.name for p in tmp_path.iterdir()] == ["toy.zarr"]  # no temporary folder left behind


def test_collect_and_show_commands(tmp_path, capsys):
    out = tmp_path / "d.zarr"
    assert main(["collect", "--task", "reach-v3", "--episodes", "1", "--n-points", "64", "--out", str(out)]) == 0
    assert "kept 1 successful episodes" in capsys.readouterr().out
    assert load_dataset(out).data["point_cloud"].shape[1:] == (64, 3)
    png = tmp_path / "d.png"
    assert main(["show", str(out), "--frames", "2", "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert main(["collect", "--task", "reech", "--episodes", "1", "--out", str(tmp_path / "x.zarr")]) == 2
    assert "did you mean reach" in capsys.readouterr().err
    assert main(["show", str(tmp_path / "missing.zarr")]) == 2


def test_a_chunk_missing_from_the_store_is_refused_naming_it_and_nothing_trains_on_zeros(tmp_path, capsys):
    path = write_dataset(tmp_path / "d.zarr", toy_episodes(lengths=(150, 60)))
    (path / "data" / "action" / "1.0").unlink()  # an interrupted copy
    with pytest.raises(DatasetError, match=r"data/action is missing 1 of its 3 chunks \(1.0\); they would read as zeros"):
        load_dataset(path)
    code = main(["train", "--dataset", str(path), "--out", str(tmp_path / "run"), "--steps", "2", "--no-eval"])
    assert code == 2 and "data/action is missing 1 of its 3 chunks" in capsys.readouterr().err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_float_episode_ends_are_read_if_whole_and_refused_if_not(tmp_path):
    path = write_dataset(tmp_path / "d.zarr", toy_episodes())
    root = zarr.open_group(path, mode="r+")
    root.create_array("meta/episode_ends", data=np.array([5.0, 8.0]), overwrite=True)
    with pytest.warns(UserWarning, match="meta/episode_ends is stored as float64; read as integers"):
        assert load_dataset(path).episode_ends.tolist() == [5, 8]
    root.create_array("meta/episode_ends", data=np.array([5.5, 8.0]), overwrite=True)
    with pytest.raises(DatasetError, match=r"meta/episode_ends must hold whole step counts, got \[5.5, 8.0\]"):
        load_dataset(path)


def test_string_valued_arrays_are_refused(tmp_path):
    path = write_dataset(tmp_path / "d.zarr", toy_episodes())
    root = zarr.open_group(path, mode="r+")
    root.create_array("data/action", data=np.array([["a"] * 4] * 8, dtype="<U1"), overwrite=True)
    with pytest.raises(DatasetError, match="data/action holds <U1 values; a dataset holds numbers"):
        load_dataset(path)


def test_one_extreme_value_that_sets_the_normalizer_range_is_named():
    from bridgepolicy.normalize import MinMaxNormalizer

    rng = np.random.default_rng(0)
    state = rng.uniform(-1, 1, (5000, 3)).astype(np.float32)
    state[1234, 2] = 1e4  # a glitch
    norm = MinMaxNormalizer({"state": 3})
    with pytest.warns(UserWarning, match=r"'state' channel 2 spans \[-0.99.*, 10000\] but 99.8% of its values lie in"):
        norm.fit({"state": torch.from_numpy(state)})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        norm.fit({"state": torch.from_numpy(state[:1234])})  # without it: no warning


def test_overwrite_replaces_only_a_dataset_this_library_wrote(tmp_path, capsys):
    mine = tmp_path / "my_files"
    mine.mkdir()
    (mine / "thesis.tex").write_text("three years")
    source = write_dataset(tmp_path / "source.zarr", toy_episodes())
    for args in (["collect", "--task", "reach", "--episodes", "1", "--out", str(mine), "--overwrite"],
                 ["convert", "dp3", str(source), "--out", str(mine), "--overwrite"]):
        assert main(args) == 2
        assert f"{mine} is a folder that this library did not write as a dataset" in capsys.readouterr().err
    assert (mine / "thesis.tex").read_text() == "three years"
    a_file = tmp_path / "notes.zarr"
    a_file.write_text("not a store")
    with pytest.raises(FileExistsError, match="is a file that this library did not write as a dataset"):
        write_dataset(a_file, toy_episodes(), overwrite=True)
    ours = write_dataset(tmp_path / "ours.zarr", toy_episodes())
    write_dataset(ours, toy_episodes(lengths=(4,)), overwrite=True)  # ours: replaced
    assert load_dataset(ours).episode_ends.tolist() == [4]


def test_an_out_that_cannot_be_written_is_found_before_collecting(tmp_path, capsys):
    (tmp_path / "a_file").write_text("")
    out = tmp_path / "a_file" / "d.zarr"
    assert main(["collect", "--task", "reach", "--episodes", "1", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (f"bridgepolicy collect: error: cannot write {out}: {tmp_path / 'a_file'} "
                                              "is a file, not a folder")


def test_metadata_that_is_not_json_is_named(tmp_path):
    path = write_dataset(tmp_path / "d.zarr", toy_episodes())
    (path / "data" / "action" / ".zarray").write_text('{"shape": [8, 4],,}')
    with pytest.raises(DatasetError, match=r"d.zarr/data/action/.zarray is not valid JSON \(.*\): the store's "
                                           "metadata is damaged"):
        load_dataset(path)
