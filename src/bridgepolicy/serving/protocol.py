"""The server's protocol: binary WebSocket frames of msgpack, checked and answered without a socket.

Numpy arrays are packed as openpi's policy server packs them, a map {"__ndarray__": True, "data": bytes,
"dtype": str, "shape": [...]}.

* on connect the server sends its metadata (``metadata``): the policy's shapes, the action range seen in
  training, the message size limit;
* a request is a map with ``observation.state`` (To, Ds) and ``observation.point_cloud`` (To, N, C)
  (for a policy that reads images, ``observation.image`` (To, H, W, 3) instead of the cloud: the metadata's
  ``observation_keys``), or each with a leading batch axis, float32 or float64 (images also uint8);
  optionally ``seed`` (int, makes the sample reproducible), ``id`` (echoed back) and ``clip`` (false turns
  clipping off);
* the reply holds ``action`` (H, Da) (or (B, H, Da)) float32, clipped to the training range,
  ``clipped`` (how many values were clipped), ``timing`` (the server's own milliseconds) and ``id``;
* a request ``{"command": "stats"}`` returns the latency percentiles of the requests served so far;
* a bad request gets ``{"error": "..."}`` naming what was wrong; the connection stays open.

The observation is checked by the policy's own ``Policy.check_observation``, the same check that guards
``predict_action_chunk`` in process.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from bridgepolicy.keys import ACTION, IMAGE, OBSERVATION_KEYS, STATE
from bridgepolicy.policies.base import Policy

OPTIONAL_KEYS = ("seed", "id", "clip")
FLOAT_DTYPES = (np.float32, np.float64)
STATS_COMMAND = "stats"


class ProtocolError(ValueError):
    """A message that does not follow the protocol; its text is sent back to the client."""


# -- msgpack with numpy arrays ------------------------------------------------------------------------
def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biufc":
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, torch.Tensor):
        return _encode(obj.detach().cpu().numpy())
    raise TypeError(f"cannot pack a {type(obj).__name__}")


def _decode(obj: dict) -> Any:
    tag = obj.get("__ndarray__", obj.get(b"__ndarray__"))
    if tag is None:
        return obj
    get = lambda k: obj.get(k, obj.get(k.encode()))  # noqa: E731 - keys arrive as str or bytes
    data, dtype, shape = get("data"), get("dtype"), get("shape")
    try:
        dtype = np.dtype(dtype.decode() if isinstance(dtype, bytes) else dtype)
        shape = tuple(int(s) for s in shape)
    except (TypeError, ValueError) as e:
        raise ProtocolError(f"malformed array: dtype {dtype!r}, shape {shape!r} ({e})") from None
    if dtype.kind not in "biufc":
        raise ProtocolError(f"arrays must hold numbers, got dtype {dtype}")
    if any(s < 0 for s in shape) or not isinstance(data, bytes) or len(data) != int(np.prod(shape)) * dtype.itemsize:
        raise ProtocolError(f"malformed array: {len(data) if isinstance(data, bytes) else type(data).__name__} "
                            f"bytes of data for shape {shape} and dtype {dtype}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def pack(obj: Any) -> bytes:
    import msgpack

    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    import msgpack

    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises several types for garbage
        raise ProtocolError(f"the message is not valid msgpack ({type(e).__name__}: {e})") from None


# -- requests and replies -----------------------------------------------------------------------------
def metadata(policy: Policy, max_message_bytes: int, max_batch: int) -> dict[str, Any]:
    """What the server tells each client on connect; refuses a policy whose normaliser is not fitted."""
    c = policy.config
    low, high = action_range(policy)
    return {
        "policy": policy.name, "state_dim": c.state_dim, "action_dim": c.action_dim, "horizon": c.horizon,
        "n_obs_steps": c.n_obs_steps, "n_action_steps": c.n_action_steps, "n_points": c.n_points,
        "point_channels": c.point_channels, "action_low": low, "action_high": high,
        "max_message_bytes": max_message_bytes, "max_batch": max_batch,
        "observation_keys": list(policy.observation_keys),
        **({"image_size": list(c.image_encoder.image_size)} if IMAGE in policy.observation_keys else {}),
    }


def action_range(policy: Policy) -> tuple[np.ndarray, np.ndarray]:
    """The per-dimension action range seen in training (the normaliser's), float32 (Da,) each."""
    low = policy.normalizer.action_min.detach().cpu().numpy().astype(np.float32)
    high = policy.normalizer.action_max.detach().cpu().numpy().astype(np.float32)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError("the policy's normalizer is not fitted: serve a trained checkpoint")
    return low, high


@dataclass
class Request:
    obs: dict[str, np.ndarray]  # float32, with a batch axis: (B, To, Ds), (B, To, N, C)
    batched: bool  # whether the client sent the batch axis (the reply keeps its shape)
    seed: int | None
    clip: bool
    id: Any = None
    command: str | None = None  # "stats": no observation


def parse(message: bytes | str, policy: Policy, max_message_bytes: int, max_batch: int) -> Request:
    """One request frame -> a checked Request; a bad one raises ProtocolError naming what is wrong."""
    if isinstance(message, str):
        raise ProtocolError("send binary msgpack frames, not text")
    if len(message) > max_message_bytes:
        raise ProtocolError(f"the message is {len(message)} bytes, over the limit of {max_message_bytes} bytes")
    request = unpack(message)
    if not isinstance(request, dict):
        raise ProtocolError(f"a request must be a msgpack map, got {type(request).__name__}")
    req_id = request.get("id")
    if "command" in request:
        if request["command"] != STATS_COMMAND:
            raise ProtocolError(f"unknown command {request['command']!r}; the only command is {STATS_COMMAND!r}")
        return Request({}, False, None, False, req_id, STATS_COMMAND)
    unknown = sorted(str(k) for k in request if k not in OBSERVATION_KEYS + OPTIONAL_KEYS)
    if unknown:
        raise ProtocolError(f"unknown keys {unknown}; a request holds {list(OBSERVATION_KEYS)} and optionally "
                            f"{list(OPTIONAL_KEYS)}")
    keys = policy.observation_keys
    missing = [k for k in keys if k not in request]
    if missing:
        raise ProtocolError(f"missing key(s) {missing}; this {policy.name} policy reads {list(keys)}")
    for key in keys:
        x = request[key]
        if not isinstance(x, np.ndarray):
            raise ProtocolError(f"{key!r} must be a numpy array, got {type(x).__name__}")
        allowed = FLOAT_DTYPES + ((np.uint8,) if key == IMAGE else ())
        if x.dtype not in allowed:
            raise ProtocolError(f"{key!r} must be {' or '.join(np.dtype(d).name for d in allowed)}, got {x.dtype}")
    batched = request[STATE].ndim == 3
    obs = {k: (request[k] if batched else request[k][None]).astype(np.float32) for k in keys}
    B = len(obs[STATE])
    if not 1 <= B <= max_batch:
        raise ProtocolError(f"batch size {B} is outside 1..{max_batch}")
    try:
        policy.check_observation(obs, stacked=True)
    except (ValueError, TypeError, KeyError) as e:
        raise ProtocolError(f"{e}" + ("" if batched else " (the request's batch axis of 1 included)")) from None
    seed = request.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise ProtocolError(f"'seed' must be a non-negative integer, got {seed!r}")
    clip = request.get("clip", True)
    if not isinstance(clip, bool):
        raise ProtocolError(f"'clip' must be true or false, got {clip!r}")
    return Request(obs, batched, seed, clip, req_id)


def action_reply(chunk: np.ndarray, request: Request, low: np.ndarray, high: np.ndarray,
                 timing: dict[str, float]) -> dict[str, Any]:
    """The reply to an inference: the chunk (clipped to [low, high] unless the request said not to). A chunk
    with NaN or inf is refused here too (the policy already refuses to return one)."""
    if not np.isfinite(chunk).all():
        raise ValueError(f"the policy returned {int((~np.isfinite(chunk)).sum())} NaN or inf action values; "
                         "no action is sent")
    n_clipped = 0
    if request.clip:
        clipped = np.clip(chunk, low, high)
        n_clipped = int(np.count_nonzero(clipped != chunk))
        chunk = clipped
    chunk = chunk.astype(np.float32)
    reply = {ACTION: chunk if request.batched else chunk[0], "clipped": n_clipped, "id": request.id,
             "timing": timing}
    if n_clipped:
        reply["warning"] = f"{n_clipped} action values fell outside the training range and were clipped"
    return reply


def error_reply(text: str, req_id: Any = None) -> dict[str, Any]:
    return {"error": text, "id": req_id if isinstance(req_id, (int, str)) else None}
