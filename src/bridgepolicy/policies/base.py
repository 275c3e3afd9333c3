"""The policy interface shared by every head, in the LeRobot manner.

A policy owns the shared stack (observation encoder, 1-D U-Net, normalizer). A head subclass only says
how it builds its training target (``compute_loss``) and how it samples (``generate``), both in
normalised units; a head with networks of its own in place of the U-Net says so (``uses_unet = False``).
Everything a user touches lives here:

* ``forward(batch) -> (loss, metrics)`` for training;
* ``predict_action_chunk(obs) -> (B, H, Da)`` in the units of the data;
* ``select_action(obs) -> (B, Da)`` with an observation history and a queue of ``n_action_steps``;
* ``reset()``; ``save_pretrained(dir)`` / ``from_pretrained(dir)`` (``config.json`` + ``model.safetensors``).

Batch keys (``bridgepolicy.keys``): ``observation.state`` (B, To, Ds), ``observation.point_cloud``
(B, To, N, C), ``action`` (B, H, Da); a head that reads images (``observation_keys``) takes
``observation.image`` (B, To, H, W, 3) in [0, 255] in place of the cloud. For ``select_action`` the
observation may also be a single step: (B, Ds), (B, N, C), (B, H, W, 3). The config owns the data windows
(``horizon``, ``n_obs_steps``, ``n_action_steps``): the training data is cut to ``config.windows``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from bridgepolicy.configs import Range, from_dict, read_json, to_dict, validate
from bridgepolicy.control import ActionChunker
from bridgepolicy.keys import ACTION, IMAGE, POINT_CLOUD, STATE
from bridgepolicy.networks.encoders import EncoderConfig, ObservationEncoder
from bridgepolicy.networks.unet import UNET_PRESETS, ConditionalUnet1D, UNetConfig
from bridgepolicy.normalize import MinMaxNormalizer

CONFIG_NAME, WEIGHTS_NAME = "config.json", "model.safetensors"


class NonFiniteActionError(RuntimeError):
    """A policy computed NaN or inf actions; they are never returned."""
FEW_POINTS_POLICIES = ("resample", "error")
LOSS_NORMS = ("l1", "l2")  # the regression-style losses a head offers


@dataclass
class PolicyConfig:
    """What every head shares: data shapes, the encoder, the U-Net. Defaults are the paper's."""

    # What the policy reads and writes: sizes of the data
    state_dim: int = 9
    """Ds, the robot state's size (MetaWorld: 9)."""
    action_dim: int = 4
    """Da, the action's size (MetaWorld: 4)."""
    n_points: int = 512
    """N, the points of each cloud."""
    point_channels: int = 3
    """C, the channels of each point the encoders read (3: xyz; extra channels such as colour are dropped)."""
    # The shared stack
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    unet: UNetConfig = field(default_factory=lambda: dataclasses.replace(UNET_PRESETS["cpu"]))
    # The windows (``windows``): the training data is cut to them, and select_action runs by them
    horizon: int = 8
    """H, the length of the action chunk the policy predicts."""
    n_obs_steps: int = 2
    """To, the observations the policy sees: the current one and To - 1 before it."""
    n_action_steps: int = 4
    """The actions of each chunk that are executed, from the last observed step on."""
    # Input handling
    few_points: str = "resample"
    """A cloud with fewer than n_points points: "resample" repeats its points cyclically up to n_points
    (exactly neutral for the max-pooled encoders) and warns once; "error" refuses it."""

    input_limit: float = 10.0
    """At inference, an input value whose normalised magnitude exceeds this is refused with an error that
    names it (the training data spans [-1, 1]; 10 is 4.5 training ranges past its edge: a sensor glitch, a
    unit mix-up, another robot's data). Values out of range by less are used as they are (the networks
    extrapolate). 0 turns the check off."""

    # value checks (``configs.validate``), extended by the heads: name -> allowed values, name -> Range
    CHOICES: ClassVar[dict[str, tuple]] = {"few_points": FEW_POINTS_POLICIES}
    LIMITS: ClassVar[dict[str, Range]] = {
        "state_dim": Range(1), "action_dim": Range(1), "n_points": Range(1), "point_channels": Range(1),
        "horizon": Range(1), "n_obs_steps": Range(1), "n_action_steps": Range(1), "input_limit": Range(0),
    }

    def __post_init__(self) -> None:
        if isinstance(self.unet, str):
            if self.unet not in UNET_PRESETS:
                raise ValueError(f"unknown U-Net preset {self.unet!r}; expected one of {list(UNET_PRESETS)}")
            self.unet = dataclasses.replace(UNET_PRESETS[self.unet])
        validate(self)
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError(
                f"n_obs_steps - 1 + n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps} "
                f"exceeds horizon {self.horizon}: the executed actions must lie inside the chunk"
            )

    @property
    def windows(self) -> dict[str, int]:
        """The training windows this policy reads: arguments of ``WindowDataset``."""
        return dict(horizon=self.horizon, n_obs_steps=self.n_obs_steps, n_action_steps=self.n_action_steps)


_REGISTRY: dict[str, type["Policy"]] = {}


class Policy(nn.Module):
    """Base class: validation, normalisation, encoding, action queue and checkpoints."""

    name: ClassVar[str]
    config_class: ClassVar[type[PolicyConfig]]
    uses_unet: ClassVar[bool] = True
    """False for a head whose own networks replace the shared U-Net (VITA): ``self.unet`` is then None."""
    observation_keys: ClassVar[tuple[str, ...]] = (STATE, POINT_CLOUD)
    """What the head reads: the state and the point cloud, or (DP) the state and the image."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "name" in cls.__dict__:
            _REGISTRY[cls.name] = cls

    def __init__(self, config: PolicyConfig, unet_input_dim: int | None = None):
        super().__init__()
        self.config = config
        c = config
        self.encoder = self.make_encoder()
        self.unet = (ConditionalUnet1D(c.action_dim, self.encoder.out_dim + self.extra_cond_dim(), c.unet,
                                       input_dim=unet_input_dim) if self.uses_unet else None)
        dims = {"action": c.action_dim, "state": c.state_dim}
        if POINT_CLOUD in self.observation_keys:
            dims["point_cloud"] = c.point_channels
        self.normalizer = MinMaxNormalizer(dims)  # images are scaled by their fixed range, [0, 255]
        self._warned_few_points = False
        self.reset()

    # -- what a head implements (normalised units) ----------------------------------------------
    def compute_loss(
        self, action: torch.Tensor, cond: torch.Tensor, obs: dict[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """action (B, H, Da), cond (B, Dc) -> (loss, metrics). Metrics are detached 0-d tensors, not floats,
        so that a step asks nothing of the device; the training loop reads them in bulk when it logs."""
        raise NotImplementedError

    def generate(
        self, cond: torch.Tensor, obs: dict[str, torch.Tensor], generator: torch.Generator | None
    ) -> torch.Tensor:
        """cond (B, Dc) -> normalised action chunk (B, H, Da)."""
        raise NotImplementedError

    def make_encoder(self) -> nn.Module:
        """The observation encoder (a module with ``out_dim``): DP3's point-cloud and state encoder."""
        c = self.config
        return ObservationEncoder(c.state_dim, c.point_channels, c.n_obs_steps, c.encoder)

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The normalised observation -> the condition (B, Dc)."""
        return self.encoder(obs["point_cloud"], obs["state"])

    def extra_cond_dim(self) -> int:
        """Features a head adds to the encoder's condition before the U-Net reads it (0: none)."""
        return 0

    def on_train_step(self, step: int, total_steps: int) -> None:
        """Called by the training loop before each step; heads with a training schedule override it."""

    # -- the user-facing interface ----------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def fit_normalizer(self, stats: dict[str, Any]) -> None:
        """stats: samples (or min/max rows) of ``action``, ``observation.state`` and, for a head that reads
        clouds, ``observation.point_cloud``."""
        values = {"action": stats[ACTION], "state": stats[STATE]}
        if "point_cloud" in self.normalizer.names:
            pc = torch.as_tensor(np.asarray(stats[POINT_CLOUD]), dtype=torch.float32)
            values["point_cloud"] = pc[..., : self.config.point_channels]
        self.normalizer.fit(values)

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        obs = self._prepare_obs(batch, stacked=True)
        B = obs["state"].shape[0]
        c = self.config
        action = _as_tensor(batch, ACTION, self.device)
        _check_shape(ACTION, action, (B, c.horizon, c.action_dim), "(B, horizon, action_dim)")
        _check_finite(ACTION, action)
        action = self.normalizer.normalize("action", action)
        return self.compute_loss(action, self.encode(obs), obs)

    @torch.inference_mode()
    def predict_action_chunk(
        self, obs: dict[str, Any], generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """obs with stacked steps (B, To, ...) -> action chunk (B, H, Da) in the data's units.

        Raises ValueError for an input value far outside the training range (``config.input_limit``) and
        NonFiniteActionError if the chunk holds NaN or inf all the same: no such action leaves."""
        prepared = self._prepare_obs(obs, stacked=True)
        self._check_input_range(prepared)
        chunk = self.normalizer.unnormalize("action", self.generate(self.encode(prepared), prepared, generator))
        if not torch.isfinite(chunk).all():
            bad = int((~torch.isfinite(chunk)).sum())
            raise NonFiniteActionError(
                f"the {self.name} policy produced {bad} NaN or inf action values from finite inputs inside its "
                f"input limit ({self.config.input_limit:g} in normalised units); its weights may be damaged: "
                "check the checkpoint (load_policy) or retrain")
        return chunk

    def _check_input_range(self, prepared: dict[str, torch.Tensor]) -> None:
        """Refuse a normalised input whose magnitude exceeds ``config.input_limit``, naming the key, the
        channel, the value and the training range."""
        limit = self.config.input_limit
        if not limit:
            return
        for name, key in (("state", STATE), ("point_cloud", POINT_CLOUD)):
            if name not in self.normalizer.names:
                continue
            x = prepared[name]
            worst = x.abs().reshape(-1, x.shape[-1]).amax(0)  # per channel
            if bool((worst > limit).any()):
                ch = int(worst.argmax())
                lo, hi = (float(getattr(self.normalizer, f"{name}_{end}")[ch]) for end in ("min", "max"))
                raw = self.normalizer.unnormalize(name, x)[..., ch].reshape(-1)
                value = float(raw[(x[..., ch].reshape(-1)).abs().argmax()])
                raise ValueError(
                    f"{key!r} channel {ch} is {value:.6g}, far outside the training range [{lo:.6g}, {hi:.6g}] "
                    f"({float(worst[ch]):.3g} in normalised units, the limit is {limit:g}): a sensor glitch or "
                    "data in other units? (PolicyConfig.input_limit sets the limit; 0 turns the check off)")

    @torch.inference_mode()
    def select_action(self, obs: dict[str, Any], generator: torch.Generator | None = None) -> torch.Tensor:
        """One action (B, Da) per call. Single-step observations (B, Ds), (B, N, C) are checked and kept in
        a history of n_obs_steps (``bridgepolicy.control.ActionChunker``); stacked ones (B, To, ...) are
        used as they are. A new chunk is predicted when the n_action_steps queued actions run out."""
        state = _as_tensor(obs, STATE, self.device)
        predict = lambda stacked: self.predict_action_chunk(stacked, generator)  # noqa: E731
        if state.dim() == 2:
            return self._chunker.step(obs, predict)
        self.check_observation(obs, stacked=True)
        if not self._chunker.queue:
            self._chunker.push_chunk(predict(obs))
        return self._chunker.queue.popleft()

    @property
    def queued_actions(self) -> int:
        """How many actions of the last chunk ``select_action`` still has to hand out."""
        return len(self._chunker.queue)

    def reset(self) -> None:
        """Forget the observation history and queued actions (call at the start of each episode)."""
        c = self.config
        self._chunker = ActionChunker(c.n_obs_steps, c.n_action_steps,
                                      check=lambda frame: self.check_observation(frame, stacked=False))

    def num_parameters(self, module: nn.Module | None = None) -> int:
        """The parameters of ``module`` (the whole policy if not given)."""
        return sum(p.numel() for p in (self if module is None else module).parameters())

    # -- checkpoints --------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write config.json and model.safetensors into directory, each by an atomic rename."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        config = {"type": self.name, **to_dict(self.config)}
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        _atomic_write(directory / WEIGHTS_NAME, lambda p: save_file(tensors, p, metadata={"type": self.name}))
        _atomic_write(directory / CONFIG_NAME, lambda p: Path(p).write_text(json.dumps(config, indent=2)))
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, map_location: str | torch.device = "cpu") -> "Policy":
        """Load a checkpoint; on the base class, the head named in config.json decides the class."""
        directory = Path(directory)
        cfg_path, weights_path = directory / CONFIG_NAME, directory / WEIGHTS_NAME
        for p in (cfg_path, weights_path):
            if not p.is_file():
                raise FileNotFoundError(f"{directory} is not a policy checkpoint: {p.name} is missing")
        raw = read_json(cfg_path)
        if not isinstance(raw, dict):
            raise ValueError(f"{cfg_path} must hold a JSON object (the policy's config), got {type(raw).__name__}")
        head = raw.pop("type", None)
        if head not in _REGISTRY:
            raise ValueError(f"{cfg_path}: unknown policy type {head!r}; expected one of {sorted(_REGISTRY)}")
        target = _REGISTRY[head]
        if cls is not Policy and target is not cls:
            raise ValueError(
                f"{directory} holds a {head!r} policy, not {cls.name!r}; load it with "
                f"bridgepolicy.policies.load_policy or {target.__name__}.from_pretrained"
            )
        policy = target(from_dict(target.config_class, raw))
        try:
            state = load_file(str(weights_path), device=str(map_location))
        except Exception as e:  # a truncated or damaged file (safetensors' own error type)
            raise ValueError(f"{weights_path} cannot be read ({e}): the file is damaged or incomplete; copy it again "
                             "or use another checkpoint") from None
        try:
            policy.load_state_dict(state, strict=True)
        except RuntimeError as e:
            raise ValueError(f"{weights_path} does not match its config.json: {e}") from None
        return policy.to(map_location).eval()

    # -- validation ---------------------------------------------------------------------------------
    def check_observation(self, obs: dict[str, Any], stacked: bool = True) -> dict[str, torch.Tensor]:
        """Check keys, shapes and values of an observation (the keys the head reads, ``observation_keys``) and
        fit its cloud to n_points; raises a ValueError, TypeError or KeyError naming what is wrong. Returns
        float32 tensors on the policy's device: {STATE: (B, To, Ds), POINT_CLOUD: (B, To, n_points,
        point_channels)} (or IMAGE: (B, To, H, W, 3)), or without the To axis for a single step
        (``stacked=False``)."""
        c = self.config
        state = _as_tensor(obs, STATE, self.device)
        To = c.n_obs_steps
        lead, lead_text = ((To,), f"n_obs_steps={To}, ") if stacked else ((), "")
        if state.dim() != 2 + stacked or state.shape[1:] != (*lead, c.state_dim):
            raise ValueError(
                f"{STATE!r} must have shape (B, {lead_text}state_dim={c.state_dim}), got {tuple(state.shape)}"
            )
        B = state.shape[0]
        _check_finite(STATE, state)
        if IMAGE in self.observation_keys:
            return {STATE: state, IMAGE: self._check_image(obs, B, lead, lead_text)}
        pc = _as_tensor(obs, POINT_CLOUD, self.device)
        if pc.dim() != 3 + stacked or pc.shape[: 1 + stacked] != (B, *lead) or pc.shape[-1] < c.point_channels:
            raise ValueError(
                f"{POINT_CLOUD!r} must have shape (B={B}, {lead_text}N, {c.point_channels} or more), "
                f"got {tuple(pc.shape)}"
            )
        _check_finite(POINT_CLOUD, pc)
        pc = pc[..., : c.point_channels]
        pc = self._fit_point_count(pc) if stacked else self._fit_point_count(pc[:, None])[:, 0]
        return {STATE: state, POINT_CLOUD: pc}

    def _check_image(self, obs: dict[str, Any], B: int, lead: tuple[int, ...], lead_text: str) -> torch.Tensor:
        """The image of an observation, checked: (B, *lead, H, W, 3) with values in [0, 255]."""
        H, W = self.config.image_encoder.image_size
        if IMAGE not in obs:
            raise KeyError(f"missing key {IMAGE!r}: the {self.name} policy reads RGB images "
                           f"(B, {lead_text}{H}, {W}, 3); got keys {sorted(obs)}")
        image = _as_tensor(obs, IMAGE, self.device)
        if tuple(image.shape) != (B, *lead, H, W, 3):
            raise ValueError(f"{IMAGE!r} must have shape (B={B}, {lead_text}H={H}, W={W}, 3), got {tuple(image.shape)}"
                             " (resize the camera's image to the policy's image_size)")
        _check_finite(IMAGE, image)
        lo, hi = float(image.min()), float(image.max())
        if lo < 0 or hi > 255:
            raise ValueError(f"{IMAGE!r} values must lie in [0, 255] (8-bit RGB), got [{lo:g}, {hi:g}]")
        return image

    def _prepare_obs(self, obs: dict[str, Any], stacked: bool) -> dict[str, torch.Tensor]:
        """``check_observation``, then normalised: {"state": (B, To, Ds), "point_cloud": (B, To, n_points, C)}
        (or "image": (B, To, H, W, 3), as it is: its encoder scales it)."""
        checked = self.check_observation(obs, stacked)
        prepared = {"state": self.normalizer.normalize("state", checked[STATE])}
        if POINT_CLOUD in checked:
            prepared["point_cloud"] = self.normalizer.normalize("point_cloud", checked[POINT_CLOUD])
        if IMAGE in checked:
            prepared["image"] = checked[IMAGE]
        return prepared

    def _fit_point_count(self, pc: torch.Tensor) -> torch.Tensor:
        N, want = pc.shape[2], self.config.n_points
        if N == want:
            return pc
        if N > want:
            raise ValueError(
                f"{POINT_CLOUD!r} has {N} points, more than the model's n_points={want} (it takes N<={want}); "
                f"downsample it (farthest-point sampling) to {want}"
            )
        if self.config.few_points == "error" or N == 0:
            raise ValueError(f"{POINT_CLOUD!r} has {N} points, the model expects n_points={want}")
        if not self._warned_few_points:
            warnings.warn(
                f"{POINT_CLOUD!r} has {N} points, fewer than n_points={want}: repeating its points to {want} "
                f"(set few_points='error' to refuse such clouds)",
                stacklevel=3,
            )
            self._warned_few_points = True
        idx = torch.arange(want, device=pc.device) % N
        return pc[:, :, idx]


def load_policy(directory: str | os.PathLike, map_location: str | torch.device = "cpu") -> Policy:
    """Load any head's checkpoint written by ``save_pretrained``."""
    return Policy.from_pretrained(directory, map_location)


def policy_types() -> list[str]:
    return sorted(_REGISTRY)


def norm_loss(norm: str, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The mean absolute ("l1") or squared ("l2") error of ``pred`` against ``target`` (``LOSS_NORMS``)."""
    return F.l1_loss(pred, target) if norm == "l1" else F.mse_loss(pred, target)


def _as_tensor(obs: dict[str, Any], key: str, device: torch.device) -> torch.Tensor:
    if not isinstance(obs, dict):
        raise TypeError(f"observation must be a dict with keys {STATE!r}, {POINT_CLOUD!r}; got {type(obs).__name__}")
    if key not in obs:
        raise KeyError(f"missing key {key!r}; got keys {sorted(obs)}")
    x = obs[key]
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{key!r} must be a torch.Tensor or numpy array, got {type(x).__name__}")
    if not (x.dtype.is_floating_point or x.dtype in (torch.int32, torch.int64, torch.uint8)):
        raise TypeError(f"{key!r} must hold real numbers, got dtype {x.dtype}")
    return x.to(device=device, dtype=torch.float32)


def _check_shape(key: str, x: torch.Tensor, want: tuple[int, ...], names: str) -> None:
    if tuple(x.shape) != want:
        raise ValueError(f"{key!r} must have shape {names} = {want}, got {tuple(x.shape)}")


def _check_finite(key: str, x: torch.Tensor) -> None:
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).sum().item()
        raise ValueError(f"{key!r} contains {bad} NaN or inf values")


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
