"""A control loop's memory: the last n_obs_steps observations and the queue of actions still to run.

``Policy.select_action`` (torch, in process) and ``PolicyClient.act`` (numpy, over the network) both keep
one, so the two cannot drift apart. Each new frame goes through the caller's ``check`` (which raises for a
bad frame and returns the frame to keep) before it is kept, and is kept as a copy: a rejected frame leaves the history as it was, and a caller that refills one
camera buffer every step gets the same actions as one that passes fresh arrays.
"""

from __future__ import annotations

import collections
from typing import Any, Callable

import numpy as np
import torch

from bridgepolicy.keys import OBSERVATION_KEYS, STATE

Frame = dict[str, Any]  # {STATE: (B, Ds), POINT_CLOUD: (B, N, C) or IMAGE: (B, H, W, 3)}, tensors or arrays


def _own(x: Any) -> Any:
    return x.detach().clone() if isinstance(x, torch.Tensor) else np.array(x, copy=True)


def _stack(xs: list[Any]) -> Any:
    return torch.stack(xs, dim=1) if isinstance(xs[0], torch.Tensor) else np.stack(xs, axis=1)


class ActionChunker:
    """History of n_obs_steps frames (the first repeated until it is full, as DP3's dataset pads episode
    starts) and a queue of the n_action_steps actions that follow the last observed step in each chunk.

        step(frame, predict)  # predict(stacked (B, To, ...)) -> chunk (B, H, Da); returns (B, Da)
    """

    def __init__(self, n_obs_steps: int, n_action_steps: int, check: Callable[[Frame], Frame] | None = None):
        if n_obs_steps < 1 or n_action_steps < 1:
            raise ValueError("n_obs_steps and n_action_steps must be at least 1")
        self.n_obs_steps, self.n_action_steps = n_obs_steps, n_action_steps
        self.check = check
        self.reset()

    def reset(self) -> None:
        """Forget the history and the queued actions (at the start of each episode)."""
        self.history: collections.deque[Frame] = collections.deque(maxlen=self.n_obs_steps)
        self.queue: collections.deque = collections.deque()

    @property
    def batch_size(self) -> int | None:
        return len(self.history[0][STATE]) if self.history else None

    def observe(self, frame: Frame) -> None:
        """Check one frame and keep a copy of it; a frame that fails its check is not kept."""
        if self.check is not None:
            frame = self.check(frame)
        B = len(frame[STATE])
        if self.history and B != self.batch_size:
            raise ValueError(f"the observation holds {B} environments but the history holds {self.batch_size}: "
                             "call reset() before changing the batch size")
        frame = {k: _own(v) for k, v in frame.items() if k in OBSERVATION_KEYS}
        if not self.history:
            self.history.extend([frame] * self.n_obs_steps)
        self.history.append(frame)

    def stacked(self) -> Frame:
        """The history as one observation: {STATE: (B, To, Ds), POINT_CLOUD: (B, To, N, C)}."""
        return {k: _stack([h[k] for h in self.history]) for k in self.history[0]}

    def push_chunk(self, chunk: Any) -> None:
        """Queue the actions of a chunk (B, H, Da) that follow the last observed step."""
        start = self.n_obs_steps - 1
        window = chunk[:, start : start + self.n_action_steps]
        self.queue.extend(window[:, i] for i in range(window.shape[1]))

    def step(self, frame: Frame, predict: Callable[[Frame], Any]) -> Any:
        """Observe a frame; ask ``predict`` for a new chunk when the queue is empty; return the next action."""
        self.observe(frame)
        if not self.queue:
            self.push_chunk(predict(self.stacked()))
        return self.queue.popleft()
