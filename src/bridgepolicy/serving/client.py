"""``PolicyClient``: a blocking client of the policy server, for scripts and a robot's control loop."""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np

from bridgepolicy.control import ActionChunker, Frame
from bridgepolicy.keys import ACTION, IMAGE, POINT_CLOUD, STATE
from bridgepolicy.serving.protocol import pack, unpack


class ServerError(RuntimeError):
    """The server answered a request with an error."""


class PolicyClient:
    """``infer(obs)`` sends one request and returns the reply; ``act(state, cloud)`` runs a control loop's
    step with the same observation history and action queue as ``Policy.select_action``."""

    def __init__(self, url: str = "ws://127.0.0.1:8765", timeout: float = 30.0):
        from websockets.sync.client import connect

        self.url, self.timeout = url, timeout
        self._stack = contextlib.ExitStack()
        self._ws = self._stack.enter_context(connect(url, max_size=None, open_timeout=timeout, compression=None))
        self.metadata = unpack(self._ws.recv(timeout=timeout))
        self._next_id = 0
        m = self.metadata
        self._chunker = ActionChunker(m["n_obs_steps"], m["n_action_steps"], check=self._check_frame)

    def infer(self, obs: dict[str, np.ndarray], seed: int | None = None, clip: bool = True) -> dict[str, Any]:
        """obs: ``observation.state`` (To, Ds) and ``observation.point_cloud`` (To, N, C) (or, for a policy
        that reads images, ``observation.image`` (To, H, W, 3)), optionally batched. Returns the reply
        (``action``, ``clipped``, ``timing``, ...); raises ServerError on an error reply."""
        request: dict[str, Any] = {k: np.asarray(obs[k]) for k in self.observation_keys if k in obs}
        request["id"] = self._next_id
        if seed is not None:
            request["seed"] = seed
        if not clip:
            request["clip"] = False
        self._next_id += 1
        reply = self.send_raw(pack(request))
        if "error" in reply:
            raise ServerError(reply["error"])
        return reply

    def send_raw(self, message: bytes | str) -> dict[str, Any]:
        """Send any frame and return the decoded reply (for tests and debugging)."""
        self._ws.send(message)
        return unpack(self._ws.recv(timeout=self.timeout))

    def stats(self) -> dict[str, Any]:
        return self.send_raw(pack({"command": "stats"}))["stats"]

    @property
    def observation_keys(self) -> tuple[str, ...]:
        """What the served policy reads (servers before this key existed served clouds only)."""
        return tuple(self.metadata.get("observation_keys", (STATE, POINT_CLOUD)))

    def act(self, state: np.ndarray, point_cloud: np.ndarray | None = None, seed: int | None = None,
            image: np.ndarray | None = None) -> np.ndarray:
        """One control step: state (Ds,) and point_cloud (N, C), or image (H, W, 3) for a policy that reads
        images -> the next action (Da,). A new chunk is requested when the queue of n_action_steps actions
        runs out."""
        frame = {STATE: np.asarray(state)[None]}
        for key, x in ((POINT_CLOUD, point_cloud), (IMAGE, image)):
            if key in self.observation_keys:
                if x is None:
                    raise ValueError(f"the served {self.metadata['policy']} policy reads {key!r}: pass it to act()")
                frame[key] = np.asarray(x)[None]
        return self._chunker.step(frame, lambda stacked: self.infer(stacked, seed=seed)[ACTION])[0]

    def _check_frame(self, frame: Frame) -> Frame:
        """The server's shape and value checks, made before a frame joins the history."""
        m = self.metadata
        checked = {k: np.asarray(frame[k], dtype=np.float32) for k in self.observation_keys}
        state = checked[STATE]
        if state.shape[1:] != (m["state_dim"],):
            raise ValueError(f"the state must have shape (state_dim={m['state_dim']},), got {state.shape[1:]}")
        cloud = checked.get(POINT_CLOUD)
        if cloud is not None and (cloud.ndim != 3 or not 1 <= cloud.shape[1] <= m["n_points"]
                                  or cloud.shape[2] < m["point_channels"]):
            raise ValueError(f"the point cloud must have shape (N<={m['n_points']}, {m['point_channels']} or more), "
                             f"got {cloud.shape[1:]}")
        image = checked.get(IMAGE)
        if image is not None and image.shape[1:] != (*m["image_size"], 3):
            raise ValueError(f"the image must have shape ({m['image_size'][0]}, {m['image_size'][1]}, 3), "
                             f"got {image.shape[1:]}")
        for key, x in checked.items():
            if not np.isfinite(x).all():
                raise ValueError(f"{key!r} contains {int((~np.isfinite(x)).sum())} NaN or inf values")
        return checked

    def reset(self) -> None:
        """Forget the observation history and queued actions (call at the start of each episode)."""
        self._chunker.reset()

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
