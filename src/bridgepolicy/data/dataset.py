"""Demonstration datasets: zarr stores in the DP3 / FlowPolicy / BridgePolicy layout, and training windows.

On disk (zarr v2 format, which the zarr 2.x of those code bases reads; T = total steps, E = episodes):

    data/point_cloud  (T, N, 3 or 6) float32      data/state   (T, Ds) float32
    data/action       (T, Da) float32             data/img     (T, H, W, 3) uint8      (optional)
    data/depth        (T, H, W) float32 (optional) meta/episode_ends (E,) int64, exclusive ends

The store's attributes record what made it (task, camera, crop, N, seeds, package versions).
Writing goes to a temporary folder beside the target that is renamed into place at the end, so a
crash never leaves a half-written dataset under the target name.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Protocol

import numpy as np
import torch

from bridgepolicy.keys import ACTION, IMAGE, POINT_CLOUD, STATE

REQUIRED = ("point_cloud", "state", "action")
OPTIONAL = ("img", "depth")


class DatasetError(ValueError):
    """A path that is not a dataset, or a store whose arrays do not fit together."""


WRITER = "bridgepolicy"  # the root attribute "written_by" of every dataset write_dataset makes


def is_library_dataset(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a dataset this library wrote: a zarr group whose attributes say so ("written_by",
    or the "source" that collect and convert recorded before that attribute existed)."""
    path = Path(path)
    try:
        attrs = json.loads((path / ".zattrs").read_text()) if (path / ".zgroup").is_file() else None
    except (OSError, ValueError):
        return False
    if not isinstance(attrs, dict) or not (path / "meta" / "episode_ends").exists():
        return False
    source = attrs.get("source")
    return (attrs.get("written_by") == WRITER or (isinstance(source, str) and source.startswith("bridgepolicy "))
            or (isinstance(source, dict) and "format" in source))


def check_target(path: str | os.PathLike, overwrite: bool) -> Path:
    """Refuse to write a dataset at ``path`` if something stands there (unless ``overwrite`` and it is a
    dataset this library wrote: anything else is never replaced) or if its folder cannot be written; called
    before the work of collecting or converting, and again by write_dataset."""
    path = Path(path)
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")
        if not is_library_dataset(path):
            what = "a file" if path.is_file() else "a folder" if path.is_dir() else "something"
            raise FileExistsError(f"{path} is {what} that this library did not write as a dataset, so --overwrite "
                                  "does not replace it: choose another --out, or move it away yourself")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise NotADirectoryError(f"cannot write {path}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise PermissionError(f"cannot write {path}: {parent} is not writable")
    return path


def write_dataset(
    path: str | os.PathLike, episodes: Iterable[dict[str, np.ndarray]], attrs: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write episodes (each a dict of arrays with a leading time axis, keys as under ``data/``).

    The target is replaced only once the new store is complete.
    """
    import numcodecs
    import zarr

    path = check_target(path, overwrite)
    episodes = list(episodes)
    if not episodes:
        raise ValueError("no episodes to write")
    keys = [k for k in (*REQUIRED, *OPTIONAL) if k in episodes[0]]
    for k in REQUIRED:
        if k not in episodes[0]:
            raise ValueError(f"episodes must hold {REQUIRED}; missing {k!r}")
    lengths = [len(ep["action"]) for ep in episodes]
    for i, ep in enumerate(episodes):
        for k in keys:
            if k not in ep or len(ep[k]) != lengths[i]:
                raise ValueError(f"episode {i}: {k!r} missing or not {lengths[i]} steps long")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        root = zarr.open_group(tmp, mode="w", zarr_format=2)
        compressor = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.BITSHUFFLE)
        for k in keys:
            data = np.concatenate([ep[k] for ep in episodes], axis=0)
            if k != "img":
                data = data.astype(np.float32)
            chunks = (min(100, len(data)), *data.shape[1:])
            # every chunk is written, zeros too, so that a missing one means a damaged store (load_dataset)
            root.create_array(f"data/{k}", data=data, chunks=chunks, compressor=compressor,
                              config={"write_empty_chunks": True})
        ends = np.cumsum(lengths).astype(np.int64)
        root.create_array("meta/episode_ends", data=ends, chunks=(len(ends),), compressor=None)
        root.attrs.update({**(attrs or {}), "written_by": WRITER})
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


@dataclass
class Demonstrations:
    """A whole dataset in memory: arrays under ``data/`` (T, ...) and exclusive ``episode_ends`` (E,)."""

    data: dict[str, np.ndarray]
    episode_ends: np.ndarray
    attrs: dict[str, Any]
    path: str | None = None
    """Where it was read from (``load_dataset``), for the errors that name it."""

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self.episode_ends[-1])

    def episode_slice(self, i: int) -> slice:
        start = 0 if i == 0 else int(self.episode_ends[i - 1])
        return slice(start, int(self.episode_ends[i]))

    def episode(self, i: int) -> dict[str, np.ndarray]:
        s = self.episode_slice(i)
        return {k: v[s] for k, v in self.data.items()}

    def fingerprint(self, keys: Iterable[str] | None = None) -> str:
        """The first 16 hex digits of a SHA-256 over the arrays (names, dtypes, shapes and bytes) and
        the episode ends: equal exactly when two datasets hold the same demonstrations, whatever the
        store's chunking or attributes. ``keys`` limits it to those arrays (``state``, ``action``,
        ``point_cloud``: the same value for a dataset collected with images as for one without)."""
        h = hashlib.sha256()
        arrays = self.data if keys is None else {k: self.data[k] for k in keys}
        for name, array in sorted({**arrays, "episode_ends": self.episode_ends}.items()):
            a = np.ascontiguousarray(array)
            h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
            h.update(a.tobytes())
        return h.hexdigest()[:16]


def load_dataset(path: str | os.PathLike, keys: Iterable[str] | None = None) -> Demonstrations:
    """Read a zarr store in the DP3 layout, checking it fits together. ``keys`` limits what is read."""
    import zarr

    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path} does not exist")
    try:
        root = zarr.open_group(path, mode="r")
        members = set(_walk(root))
    except Exception as e:  # not a zarr group at all, or metadata that does not parse
        if (broken := _unparsable_metadata(path)) is not None:
            raise DatasetError(f"{broken} is not valid JSON ({e}): the store's metadata is damaged") from None
        raise DatasetError(f"{path} is not a zarr dataset ({type(e).__name__}: {e})") from None
    missing = [f"data/{k}" for k in REQUIRED if f"data/{k}" not in members]
    if "meta/episode_ends" not in members:
        missing.append("meta/episode_ends")
    if missing:
        raise DatasetError(
            f"{path} is not a demonstration dataset: missing {', '.join(missing)} "
            f"(expected data/point_cloud, data/state, data/action and meta/episode_ends)"
        )
    wanted = list(keys) if keys is not None else [k for k in (*REQUIRED, *OPTIONAL) if f"data/{k}" in members]
    names = [f"data/{k}" for k in wanted] + ["meta/episode_ends"]
    for name in names:  # a chunk missing from the store would read as its fill value: refuse instead
        check_complete(path, name, root[name], strict=name.removeprefix("data/") not in OPTIONAL)
    try:
        arrays = {name: np.asarray(root[name][:]) for name in names}
    except Exception as e:
        raise DatasetError(f"{path}: could not read the arrays ({type(e).__name__}: {e}); the store may be truncated") from None
    for name, a in arrays.items():
        if a.dtype.kind not in "biuf":
            raise DatasetError(f"{path}: {name} holds {a.dtype} values; a dataset holds numbers")
    ends = _episode_ends(path, arrays.pop("meta/episode_ends"))
    data = {name.removeprefix("data/"): a for name, a in arrays.items()}
    _check_consistent(path, data, ends)
    return Demonstrations(data, ends, dict(root.attrs), str(path))


def check_complete(path: Path, name: str, array, strict: bool = True) -> None:
    """Refuse an array that lacks chunks (an interrupted copy or sync): zarr would read them as the fill
    value, all zeros, without a word. Names the missing chunks when the store is a folder. ``strict=False``
    (images and depth, where a store written by zarr's defaults leaves all-zero chunks out) warns instead."""
    if array.nchunks_initialized == array.nchunks:
        return
    grid = [range(-(-n // c)) for n, c in zip(array.shape, array.chunks)]
    present = {f.name for f in (path / name).iterdir()} if (path / name).is_dir() else set()
    separator = "/" if any((path / name / f).is_dir() for f in present) else "."
    expected = [separator.join(map(str, idx)) for idx in np.ndindex(*[len(g) for g in grid])]
    missing = [k for k in expected if k not in present and not (path / name / k).exists()]
    shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
    if not strict:
        warnings.warn(f"{path}: {name} has no stored chunk {shown or ''} of {array.nchunks}: read as zeros (all-zero "
                      "chunks that the writer left out, or a damaged copy)", stacklevel=3)
        return
    raise DatasetError(f"{path}: {name} is missing {array.nchunks - array.nchunks_initialized} of its {array.nchunks} "
                       f"chunks ({shown or 'in its store'}); they would read as zeros. Copy the dataset again "
                       "or collect it anew")


def _episode_ends(path: Path, ends: np.ndarray) -> np.ndarray:
    """meta/episode_ends as integers; float values are accepted only when they are whole numbers."""
    if ends.dtype.kind == "f":
        if not np.all(np.isfinite(ends)) or not np.all(ends == np.round(ends)):
            raise DatasetError(f"{path}: meta/episode_ends must hold whole step counts, got {ends.tolist()[:10]}")
        warnings.warn(f"{path}: meta/episode_ends is stored as {ends.dtype}; read as integers", stacklevel=3)
    return ends.astype(np.int64)


def _unparsable_metadata(path: Path) -> Path | None:
    """The first of a zarr store's metadata files (.zgroup, .zarray, .zattrs, zarr.json) that is not JSON."""
    for f in sorted(path.rglob("*")):
        if f.name in (".zgroup", ".zarray", ".zattrs", "zarr.json") and f.is_file():
            try:
                json.loads(f.read_text())
            except (ValueError, UnicodeDecodeError):
                return f
    return None


def _walk(group, prefix: str = "") -> Iterable[str]:
    for name, member in group.members():
        full = f"{prefix}{name}"
        if hasattr(member, "members"):
            yield from _walk(member, full + "/")
        else:
            yield full


def _check_consistent(path: Path, data: dict[str, np.ndarray], ends: np.ndarray) -> None:
    if ends.ndim != 1 or len(ends) == 0:
        raise DatasetError(f"{path}: meta/episode_ends must be a non-empty 1-D array, got shape {ends.shape}")
    if ends[0] <= 0 or np.any(np.diff(ends) <= 0):
        raise DatasetError(f"{path}: meta/episode_ends must be positive and strictly increasing, got {ends.tolist()[:10]}")
    lengths = {k: len(v) for k, v in data.items()}
    if len(set(lengths.values())) > 1:
        raise DatasetError(f"{path}: the data arrays differ in length: {lengths}")
    T = next(iter(lengths.values()))
    if ends[-1] != T:
        raise DatasetError(
            f"{path}: meta/episode_ends ends at {ends[-1]} but the data hold {T} steps "
            f"({'past the data: truncated store?' if ends[-1] > T else 'steps after the last episode'})"
        )
    if "point_cloud" in data and (data["point_cloud"].ndim != 3 or data["point_cloud"].shape[-1] not in (3, 6)):
        raise DatasetError(f"{path}: data/point_cloud must be (T, N, 3 or 6), got {data['point_cloud'].shape}")
    for k in ("state", "action"):
        if k in data and data[k].ndim != 2:
            raise DatasetError(f"{path}: data/{k} must be (T, D), got {data[k].shape}")


def split_episodes(n_episodes: int, val_ratio: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Episode indices (train, val); at least one training episode, ``round(val_ratio * n)`` for validation."""
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"val_ratio must lie in [0, 1), got {val_ratio}")
    n_val = min(int(round(val_ratio * n_episodes)), n_episodes - 1)
    perm = np.random.default_rng(seed).permutation(n_episodes)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class WindowDataset(torch.utils.data.Dataset):
    """Training windows: n_obs_steps observations and ``horizon`` actions starting at the same step.

    As in DP3's sampler, windows may start up to ``n_obs_steps - 1`` steps before an episode and end up
    to ``n_action_steps - 1`` steps after it; the missing frames repeat the episode's first or last frame.
    Items: ``observation.state`` (To, Ds), ``observation.point_cloud`` (To, N, C), ``action`` (H, Da); with
    ``keys`` naming ``observation.image``, the stored RGB frames (To, H, W, 3) uint8 as well (or instead of
    the cloud, when ``keys`` leaves it out).
    """

    def __init__(
        self,
        demos: Demonstrations,
        horizon: int = 8,
        n_obs_steps: int = 2,
        n_action_steps: int = 4,
        episodes: Iterable[int] | None = None,
        keys: Iterable[str] = (STATE, POINT_CLOUD),
    ):
        self.keys = tuple(keys)
        if IMAGE in self.keys and "img" not in demos.data:
            raise DatasetError(f"{demos.path or 'the dataset'} holds no RGB images (data/img), which a policy that reads "
                               "images needs: "
                               "collect the demonstrations again with `bridgepolicy collect --save-image` (the same "
                               "--seed gives the same episodes, with their images)")
        self.demos = demos
        self.horizon, self.n_obs_steps = horizon, n_obs_steps
        pad_before, pad_after = n_obs_steps - 1, n_action_steps - 1
        self.episodes = np.asarray(list(range(demos.n_episodes) if episodes is None else episodes), dtype=np.int64)
        frames = []  # per window, the stored frame of each of its horizon steps
        for e in self.episodes:
            s = demos.episode_slice(int(e))
            length = s.stop - s.start
            starts = np.arange(-pad_before, length - horizon + pad_after + 1)
            # frames before the episode repeat its first frame, frames after it its last one
            frames.append(s.start + np.clip(starts[:, None] + np.arange(horizon), 0, length - 1))
        self.frames = np.concatenate(frames) if frames else np.zeros((0, horizon), dtype=np.int64)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.batch(np.array([i])).items()}

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        """Windows ``indices`` stacked: (B, To, ...) observations and (B, H, Da) actions, gathered at once."""
        f = self.frames[np.asarray(indices)]
        obs = f[:, : self.n_obs_steps]
        d = self.demos.data
        out = {STATE: torch.from_numpy(d["state"][obs].astype(np.float32, copy=False))}
        if POINT_CLOUD in self.keys:
            out[POINT_CLOUD] = torch.from_numpy(d["point_cloud"][obs].astype(np.float32, copy=False))
        if IMAGE in self.keys:
            out[IMAGE] = torch.from_numpy(d["img"][obs])  # uint8: the policy scales it
        out[ACTION] = torch.from_numpy(d["action"][f].astype(np.float32, copy=False))
        return out

    def normalizer_stats(self) -> dict[str, np.ndarray]:
        """Per-channel samples for ``Policy.fit_normalizer``, from this split's episodes only."""
        rows = np.concatenate([np.arange(*self.demos.episode_slice(int(e)).indices(self.demos.n_steps)) for e in self.episodes])
        stats = {ACTION: self.demos.data["action"][rows], STATE: self.demos.data["state"][rows]}
        if POINT_CLOUD in self.keys:
            stats[POINT_CLOUD] = cloud_stats(self.demos.data["point_cloud"][rows])
        return stats


def cloud_stats(points: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Rows for the normaliser from clouds (..., C): the min and the max per channel over every point (all
    the normaliser's range needs), then up to 100,000 of the points evenly spread, by which it can tell
    whether a few outlying points set that range."""
    flat = points.reshape(-1, points.shape[-1])
    sample = flat[:: max(1, len(flat) // 100_000)]
    if isinstance(flat, torch.Tensor):
        return torch.cat([flat.amin(0, keepdim=True), flat.amax(0, keepdim=True), sample])
    return np.concatenate([flat.min(0, keepdims=True), flat.max(0, keepdims=True), sample])


class WindowSource(Protocol):
    """What the training loop reads: ``WindowDataset`` and ``InMemoryWindows`` are two."""

    def __len__(self) -> int: ...

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]: ...

    def normalizer_stats(self) -> dict[str, Any]: ...


class InMemoryWindows:
    """Windows already cut, held as tensors with a leading window axis: ``observation.state`` (W, To, Ds),
    ``observation.point_cloud`` (W, To, N, C), ``action`` (W, H, Da), and optionally ``observation.image``
    (W, To, H, W, 3). For synthetic problems and data made
    in a script; ``train(config, data=InMemoryWindows(...))`` trains on them."""

    def __init__(self, windows: dict[str, torch.Tensor], attrs: dict[str, Any] | None = None):
        missing = [k for k in (STATE, POINT_CLOUD, ACTION) if k not in windows]
        if missing:
            raise ValueError(f"in-memory windows need {[STATE, POINT_CLOUD, ACTION]}; missing {missing}")
        lengths = {k: len(windows[k]) for k in (STATE, POINT_CLOUD, ACTION)}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"the in-memory windows differ in number: {lengths}")
        self.windows = {k: torch.as_tensor(windows[k], dtype=torch.float32) for k in (STATE, POINT_CLOUD, IMAGE, ACTION)
                        if k in windows}
        self.attrs = dict(attrs or {})
        self.n_obs_steps = self.windows[STATE].shape[1]
        self.horizon = self.windows[ACTION].shape[1]

    def __len__(self) -> int:
        return len(self.windows[ACTION])

    def batch(self, indices: np.ndarray) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(np.asarray(indices), dtype=torch.long)
        return {k: v[idx] for k, v in self.windows.items()}

    def normalizer_stats(self) -> dict[str, Any]:
        w = self.windows
        return {ACTION: w[ACTION].flatten(0, 1), STATE: w[STATE].flatten(0, 1),
                POINT_CLOUD: cloud_stats(w[POINT_CLOUD])}


def data_shapes(data: Demonstrations | WindowSource) -> dict[str, Any]:
    """state_dim, action_dim and n_points of a dataset or of a window source (from its first window), and
    image_size (H, W) where it holds images."""
    if isinstance(data, Demonstrations):
        d = data.data
        shapes = dict(state_dim=d["state"].shape[1], action_dim=d["action"].shape[1], n_points=d["point_cloud"].shape[1])
        if "img" in d:
            shapes["image_size"] = tuple(d["img"].shape[1:3])
        return shapes
    first = data.batch(np.array([0]))
    shapes = dict(state_dim=first[STATE].shape[-1], action_dim=first[ACTION].shape[-1],
                  n_points=first[POINT_CLOUD].shape[2])
    if IMAGE in first:
        shapes["image_size"] = tuple(first[IMAGE].shape[2:4])
    return shapes
