"""Recorded demonstrations from other layouts into this project's zarr datasets.

    bridgepolicy convert dp3 real_robot.zarr --out demos.zarr --n-points 2048
    bridgepolicy convert robomimic demos.hdf5 --out demos.zarr --state-keys robot0_eef_pos robot0_gripper_qpos
    bridgepolicy convert lerobot path/to/lerobot_dataset --out demos.zarr

Sources:

* ``dp3``: DP3's zarr (``data/point_cloud`` (T, N, 3 or 6), ``data/state`` or ``data/agent_pos``,
  ``data/action``, ``meta/episode_ends``), as its real-robot and simulation scripts write it;
* ``robomimic``: HDF5 with ``data/demo_<i>/obs/<key>`` and ``data/demo_<i>/actions``; the state is the
  concatenation of ``state_keys``, the cloud is ``obs/<point_cloud_key>`` (T, N, C); an optional
  ``mask/<filter_key>`` (robomimic's train / valid split) selects demos;
* ``lerobot``: a LeRobot v3 (or v2.x) dataset folder: ``meta/info.json`` and parquet files under
  ``data/`` with ``observation.state``, ``action``, a fixed-size point-cloud column whose shape
  info.json gives as [N, C], ``episode_index`` and ``frame_index``.

Every converter checks the source, can crop and farthest-point sample the clouds to ``n_points`` and
drop colours, and returns a report of what it converted. The output is written by atomic rename.
"""

from __future__ import annotations

import json
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from bridgepolicy import pointcloud as pcl
from bridgepolicy.configs import read_json
from bridgepolicy.data.dataset import DatasetError, check_complete, check_target, write_dataset

FORMATS = ("dp3", "robomimic", "lerobot")
ROBOMIMIC_STATE_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


class ConversionError(DatasetError):
    """A source that is not in the layout its converter reads."""


@dataclass
class CloudOptions:
    """What happens to each frame's cloud on the way in."""

    n_points: int | None = None  # farthest-point sample to this many (None: keep the source's count)
    xyz_only: bool = False  # drop colour channels
    crop_low: tuple[float, float, float] | None = None  # a box in the cloud's frame, applied before sampling
    crop_high: tuple[float, float, float] | None = None
    fps: str = "bucket"

    def __post_init__(self) -> None:
        if (self.crop_low is None) != (self.crop_high is None):
            raise ValueError("give both crop_low and crop_high, or neither")
        if self.crop_low is not None:
            pcl.crop(np.zeros((0, 3)), self.crop_low, self.crop_high)
        if self.n_points is not None and self.n_points < 1:
            raise ValueError(f"n_points must be positive, got {self.n_points}")

    def apply(self, clouds: np.ndarray) -> tuple[np.ndarray, int]:
        """(T, M, C) -> (T, n_points, C or 3) float32, and how many frames had too few points (their
        points are repeated up to n_points, which the max-pooled encoders do not see)."""
        if self.xyz_only:
            clouds = clouds[..., :3]
        if self.crop_low is None and (self.n_points is None or self.n_points == clouds.shape[1]):
            return clouds.astype(np.float32), 0
        out, few = [], 0
        n = self.n_points or clouds.shape[1]
        for t, frame in enumerate(clouds):
            if self.crop_low is not None:
                frame = pcl.crop(frame, self.crop_low, self.crop_high)
            if len(frame) == 0:
                raise ConversionError(f"frame {t}: the crop box {self.crop_low}..{self.crop_high} keeps no points")
            few += len(frame) < n
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # counted and reported once instead
                out.append(frame[pcl.farthest_point_sample(frame, n, self.fps)])
        return np.stack(out).astype(np.float32), few


@dataclass
class ConversionReport:
    source_format: str
    source: str
    episodes: int = 0
    steps: int = 0
    state_dim: int = 0
    action_dim: int = 0
    points_in: int = 0
    points_out: int = 0
    channels: int = 0
    skipped: list[str] = field(default_factory=list)
    few_point_frames: int = 0  # frames with fewer points than asked for, after the crop

    def summary(self) -> str:
        text = (f"{self.source_format} {self.source}: {self.episodes} episodes, {self.steps} steps; state {self.state_dim}, "
                f"action {self.action_dim}, {self.points_in} -> {self.points_out} points x {self.channels} channels")
        if self.few_point_frames:
            text += (f"; {self.few_point_frames} frames kept fewer than {self.points_out} points after the crop "
                     "(their points are repeated)")
        if self.skipped:
            text += f"; skipped {len(self.skipped)}: " + "; ".join(self.skipped)
        return text


def convert(fmt: str, source: str | os.PathLike, out: str | os.PathLike, cloud: CloudOptions | None = None,
            overwrite: bool = False, **options: Any) -> ConversionReport:
    """Convert ``source`` in format ``fmt`` (one of FORMATS) into a dataset at ``out``."""
    readers = {"dp3": read_dp3, "robomimic": read_robomimic, "lerobot": read_lerobot}
    if fmt not in readers:
        raise ValueError(f"unknown source format {fmt!r}; expected one of {FORMATS}")
    source = Path(source)
    if not source.exists():
        raise FileNotFoundError(f"{source} does not exist")
    out = check_target(out, overwrite)  # fail before the (possibly long) read
    cloud = cloud or CloudOptions()
    report = ConversionReport(fmt, str(source))
    episodes, attrs = readers[fmt](source, **options)
    converted = []
    for i, ep in enumerate(episodes):
        if len(ep["action"]) == 0:
            report.skipped.append(f"episode {i} is empty")
            continue
        _check_episode(i, ep)
        report.points_in = ep["point_cloud"].shape[1]
        clouds, few = cloud.apply(ep["point_cloud"])
        report.few_point_frames += few
        converted.append({**ep, "point_cloud": clouds})
    counts = sorted({e["point_cloud"].shape[1] for e in converted})
    if len(counts) > 1:
        raise ConversionError(f"{source}: the episodes' clouds hold different numbers of points {counts}; "
                              "sample them to one count with n_points (--n-points)")
    if not converted:
        raise ConversionError(f"{source}: no episodes to convert" + (f" ({'; '.join(report.skipped)})" if report.skipped else ""))
    first = converted[0]
    report.episodes, report.steps = len(converted), sum(len(e["action"]) for e in converted)
    report.state_dim, report.action_dim = first["state"].shape[1], first["action"].shape[1]
    report.points_out, report.channels = first["point_cloud"].shape[1:]
    attrs = {**attrs, "source": {"format": fmt, "path": str(source.resolve())},
             "n_points": int(report.points_out), "converted": report.summary()}
    write_dataset(out, converted, attrs=attrs, overwrite=overwrite)
    return report


def _check_episode(i: int, ep: dict[str, np.ndarray]) -> None:
    T = len(ep["action"])
    pc, state, action = ep["point_cloud"], ep["state"], ep["action"]
    if pc.ndim != 3 or pc.shape[-1] not in (3, 6):
        raise ConversionError(f"episode {i}: point clouds must be (T, N, 3 or 6), got {pc.shape}")
    if state.ndim != 2 or action.ndim != 2:
        raise ConversionError(f"episode {i}: state and action must be (T, D), got {state.shape} and {action.shape}")
    if not len(pc) == len(state) == T:
        raise ConversionError(f"episode {i}: {len(pc)} clouds, {len(state)} states and {T} actions differ in length")
    for name, x in (("point_cloud", pc), ("state", state), ("action", action)):
        if not np.isfinite(x).all():
            raise ConversionError(f"episode {i}: {name} contains {int((~np.isfinite(x)).sum())} NaN or inf values")


# -- DP3 zarr -----------------------------------------------------------------------------------------

def read_dp3(source: Path, keep_images: bool = False) -> tuple[list[dict], dict]:
    import zarr

    try:
        root = zarr.open_group(source, mode="r")
    except Exception as e:
        raise ConversionError(f"{source} is not a zarr store ({type(e).__name__}: {e})") from None
    if "data" not in root or "meta" not in root or "episode_ends" not in root["meta"]:
        raise ConversionError(f"{source}: a DP3 store holds data/ and meta/episode_ends; found {sorted(root.keys())}")
    data = root["data"]
    state_key = next((k for k in ("state", "agent_pos") if k in data), None)
    missing = [k for k, ok in (("point_cloud", "point_cloud" in data), ("state or agent_pos", state_key),
                               ("action", "action" in data)) if not ok]
    if missing:
        raise ConversionError(f"{source}: data/ lacks {', '.join(missing)}; it holds {sorted(data.keys())}")
    arrays = {"point_cloud": data["point_cloud"], "state": data[state_key], "action": data["action"]}
    if keep_images:
        arrays.update({k: data[k] for k in ("img", "depth") if k in data})
    check_complete(source, "meta/episode_ends", root["meta/episode_ends"])
    for k, a in arrays.items():  # a missing chunk would read as zeros
        check_complete(source, f"data/{k if k != 'state' else state_key}", a, strict=k in ("point_cloud", "state", "action"))
    ends = np.asarray(root["meta/episode_ends"][:]).astype(np.int64)
    lengths = {k: a.shape[0] for k, a in arrays.items()}
    if len(set(lengths.values())) != 1 or ends.ndim != 1 or len(ends) == 0 or ends[-1] != lengths["action"] \
            or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
        raise ConversionError(f"{source}: meta/episode_ends {ends.tolist()[:5]}... (last {ends[-1] if len(ends) else None}) "
                              f"does not fit the arrays' lengths {lengths}")
    episodes, start = [], 0
    for end in ends:
        episodes.append({k: np.asarray(a[start:end]) for k, a in arrays.items()})
        start = int(end)
    return episodes, {"source_attrs": _jsonable(dict(root.attrs))}


# -- robomimic HDF5 -----------------------------------------------------------------------------------

def read_robomimic(source: Path, state_keys: Iterable[str] | None = None,
                   point_cloud_key: str = "point_cloud", filter_key: str | None = None) -> tuple[list[dict], dict]:
    import h5py

    state_keys = list(state_keys or ROBOMIMIC_STATE_KEYS)
    try:
        f = h5py.File(source, "r")
    except OSError as e:
        raise ConversionError(f"{source} is not an HDF5 file ({e})") from None
    with f:
        if "data" not in f:
            raise ConversionError(f"{source}: a robomimic file holds a 'data' group; found {sorted(f.keys())}")
        names = sorted((k for k in f["data"] if re.fullmatch(r"demo_\d+", k)), key=lambda k: int(k.split("_")[1]))
        if filter_key is not None:
            if f"mask/{filter_key}" not in f:
                have = sorted(f["mask"].keys()) if "mask" in f else []
                raise ConversionError(f"{source}: no mask/{filter_key}; the file's masks are {have}")
            wanted = {n.decode() if isinstance(n, bytes) else str(n) for n in f[f"mask/{filter_key}"][:]}
            names = [n for n in names if n in wanted]
        if not names:
            raise ConversionError(f"{source}: data/ holds no demo_<i> groups")
        episodes = []
        for name in names:
            demo = f["data"][name]
            if "obs" not in demo or "actions" not in demo:
                raise ConversionError(f"{source}: data/{name} lacks obs/ or actions")
            obs = demo["obs"]
            absent = [k for k in [*state_keys, point_cloud_key] if k not in obs]
            if absent:
                raise ConversionError(f"{source}: data/{name}/obs lacks {absent}; it holds {sorted(obs.keys())} "
                                      f"(choose them with state_keys / --state-keys and point_cloud_key)")
            parts = [np.asarray(obs[k][:], dtype=np.float32).reshape(len(obs[k]), -1) for k in state_keys]
            episodes.append({"point_cloud": np.asarray(obs[point_cloud_key][:]),
                             "state": np.concatenate(parts, axis=1), "action": np.asarray(demo["actions"][:])})
        env_args = f["data"].attrs.get("env_args")
    attrs = {"state_keys": state_keys, "demos": names}
    if env_args is not None:
        attrs["env_args"] = env_args.decode() if isinstance(env_args, bytes) else str(env_args)
    return episodes, attrs


# -- LeRobot parquet ----------------------------------------------------------------------------------

def read_lerobot(source: Path, state_key: str = "observation.state",
                 action_key: str = "action", point_cloud_key: str = "observation.point_cloud") -> tuple[list[dict], dict]:
    import pyarrow.parquet as pq

    info_path = source / "meta" / "info.json"
    if not info_path.is_file():
        raise ConversionError(f"{source}: a LeRobot dataset has meta/info.json")
    info = read_json(info_path)
    version = str(info.get("codebase_version", ""))
    if not re.match(r"v[23]\.", version):
        raise ConversionError(f"{info_path}: codebase_version {version!r}; this reads LeRobot v3.x (and v2.x) datasets")
    features = info.get("features", {})
    shapes = {}
    for key in (state_key, action_key, point_cloud_key):
        if key not in features:
            raise ConversionError(f"{info_path}: no feature {key!r}; the dataset has {sorted(features)}")
        shapes[key] = tuple(int(s) for s in features[key]["shape"])
    if len(shapes[point_cloud_key]) != 2:
        raise ConversionError(f"{info_path}: {point_cloud_key!r} must be a fixed-size [N, C] feature, "
                              f"got shape {list(shapes[point_cloud_key])}")
    files = sorted((source / "data").rglob("*.parquet"))
    if not files:
        raise ConversionError(f"{source}: no parquet files under data/")
    columns = [state_key, action_key, point_cloud_key, "episode_index", "frame_index"]
    parts: dict[str, list[np.ndarray]] = {c: [] for c in columns}
    for path in files:
        try:
            table = pq.read_table(path, columns=columns)
        except Exception as e:
            raise ConversionError(f"{path}: could not read columns {columns} ({type(e).__name__}: {e})") from None
        for c in columns:
            shape = shapes.get(c, ())
            parts[c].append(_column(table, c, shape, path))
    cols = {c: np.concatenate(v) for c, v in parts.items()}
    if "total_frames" in info and len(cols["episode_index"]) != info["total_frames"]:
        raise ConversionError(f"{source}: info.json says {info['total_frames']} frames, the parquet files hold "
                              f"{len(cols['episode_index'])}")
    order = np.lexsort((cols["frame_index"], cols["episode_index"]))
    cols = {c: v[order] for c, v in cols.items()}
    episodes = []
    for e in np.unique(cols["episode_index"]):
        rows = np.flatnonzero(cols["episode_index"] == e)
        frames = cols["frame_index"][rows]
        if not np.array_equal(frames, np.arange(len(rows))):
            raise ConversionError(f"{source}: episode {int(e)} has frame_index {frames[:5].tolist()}... "
                                  f"instead of 0..{len(rows) - 1} (missing or repeated frames)")
        episodes.append({"point_cloud": cols[point_cloud_key][rows], "state": cols[state_key][rows],
                         "action": cols[action_key][rows]})
    if "total_episodes" in info and len(episodes) != info["total_episodes"]:
        raise ConversionError(f"{source}: info.json says {info['total_episodes']} episodes, the files hold {len(episodes)}")
    return episodes, {"fps": info.get("fps"), "robot_type": info.get("robot_type"), "codebase_version": version}


def _column(table, name: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    """A parquet column of fixed-shape lists (nested or flat) -> (rows, *shape)."""
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    if col.null_count:
        raise ConversionError(f"{path}: column {name!r} has {col.null_count} missing values")
    while pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type):
        if col.flatten().null_count:
            raise ConversionError(f"{path}: column {name!r} holds missing values")
        col = col.flatten()
    values = col.to_numpy(zero_copy_only=False)
    size = int(np.prod(shape)) if shape else 1
    if values.size != len(table) * size:
        raise ConversionError(f"{path}: column {name!r} holds {values.size} values for {len(table)} rows, "
                              f"not {size} per row (its shape in info.json is {list(shape)})")
    return values.reshape(len(table), *shape)


def _jsonable(obj: Any) -> Any:
    try:
        json.dumps(obj)
        return obj
    except TypeError:
        return json.loads(json.dumps(obj, default=str))
