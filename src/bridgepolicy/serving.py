"""A policy server for a robot's control loop: observations in, action chunks out, over WebSocket.

    bridgepolicy serve RUN_OR_CHECKPOINT --host 127.0.0.1 --port 8765 --warmup 3

Protocol (binary WebSocket frames, msgpack; numpy arrays packed as openpi's policy server packs them,
a map {"__ndarray__": True, "data": bytes, "dtype": str, "shape": [...]}):

* on connect the server sends its metadata: the policy's shapes, the action range seen in training,
  the message size limit;
* a request is a map with ``observation.state`` (To, Ds) and ``observation.point_cloud`` (To, N, C),
  or both with a leading batch axis, float32 or float64; optionally ``seed`` (int, makes the sample
  reproducible), ``id`` (echoed back) and ``clip`` (false turns clipping off);
* the reply holds ``action`` (H, Da) (or (B, H, Da)) float32, clipped to the training range,
  ``clipped`` (how many values were clipped), ``timing`` (the server's own milliseconds) and ``id``;
* a request ``{"command": "stats"}`` returns the latency percentiles of the requests served so far;
* a bad request gets ``{"error": "..."}`` naming what was wrong; the connection stays open.

Requests from any number of connections are served one inference at a time (one model in memory), all
on one thread: ``serve_forever`` runs them on the thread that calls it (the main thread for ``bridgepolicy
serve``), ``start`` on a thread of its own. Keeping torch's work on one thread matters on small CPUs: once
a thread has run torch's OpenMP pool, a second thread's pool competes with its spinning workers (on two
cores, a cpu-preset inference measured 38 ms on the thread that built the model and 115 ms on another).
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import logging
import queue
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from bridgepolicy.policies.base import ACTION, POINT_CLOUD, STATE, Policy

log = logging.getLogger("bridgepolicy.serve")

REQUEST_KEYS = (STATE, POINT_CLOUD)
OPTIONAL_KEYS = ("seed", "id", "clip")
FLOAT_DTYPES = (np.float32, np.float64)


# -- msgpack with numpy arrays ------------------------------------------------------------------------

class ProtocolError(ValueError):
    """A message that does not follow the protocol; its text is sent back to the client."""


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


# -- the server ---------------------------------------------------------------------------------------

@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8765  # 0 picks a free port (see PolicyServer.port)
    max_message_bytes: int = 16 * 2**20  # larger requests get an error reply
    max_batch: int = 64
    warmup: int = 0  # inferences run at start so the first real request is not slow
    log_every: int = 100  # log the latency percentiles every this many requests (0: never)


class PolicyServer:
    """Serves one policy. ``handle(message) -> reply`` is the whole protocol and needs no socket;
    ``start()`` / ``serve_forever()`` put it on a WebSocket."""

    def __init__(self, policy: Policy, config: ServerConfig | None = None):
        self.policy = policy.eval()
        self.config = config or ServerConfig()
        c = policy.config
        self.action_low = policy.normalizer.action_min.detach().cpu().numpy().astype(np.float32)
        self.action_high = policy.normalizer.action_max.detach().cpu().numpy().astype(np.float32)
        if not (np.isfinite(self.action_low).all() and np.isfinite(self.action_high).all()):
            raise ValueError("the policy's normalizer is not fitted: serve a trained checkpoint")
        self.metadata = {
            "policy": policy.name,
            "state_dim": c.state_dim,
            "action_dim": c.action_dim,
            "horizon": c.horizon,
            "n_obs_steps": c.n_obs_steps,
            "n_action_steps": c.n_action_steps,
            "n_points": c.n_points,
            "point_channels": c.point_channels,
            "action_low": self.action_low,
            "action_high": self.action_high,
            "max_message_bytes": self.config.max_message_bytes,
            "max_batch": self.config.max_batch,
        }
        self._lock = threading.Lock()  # one inference at a time when no inference thread runs
        self._stats_lock = threading.Lock()
        self._jobs: queue.Queue = queue.Queue()
        self._inference_thread: threading.Thread | None = None
        self._looping = False
        self._stop = threading.Event()
        self._interrupted = False  # set by serve_forever's signal handler
        self._latency_ms: collections.deque = collections.deque(maxlen=10_000)
        self.requests = 0
        self.errors = 0
        self._server = None
        self._thread: threading.Thread | None = None

    # protocol
    def handle(self, message: bytes | str) -> bytes:
        """One request frame -> one reply frame (never raises for bad input)."""
        t0 = time.perf_counter()
        req_id = None
        try:
            if isinstance(message, str):
                raise ProtocolError("send binary msgpack frames, not text")
            if len(message) > self.config.max_message_bytes:
                raise ProtocolError(f"the message is {len(message)} bytes, over the limit of "
                                    f"{self.config.max_message_bytes} bytes")
            request = unpack(message)
            if not isinstance(request, dict):
                raise ProtocolError(f"a request must be a msgpack map, got {type(request).__name__}")
            req_id = request.get("id")
            if request.get("command") == "stats":
                return pack({"stats": self.stats(), "id": req_id})
            obs, batched, seed, clip = self._validate(request)
            t1 = time.perf_counter()
            chunk, queue_ms, infer_ms = self._run(obs, seed)
            n_clipped = 0
            if clip:
                clipped = np.clip(chunk, self.action_low, self.action_high)
                n_clipped = int(np.count_nonzero(clipped != chunk))
                chunk = clipped
            reply = {
                "action": chunk.astype(np.float32) if batched else chunk[0].astype(np.float32),
                "clipped": n_clipped,
                "id": req_id,
            }
            if n_clipped:
                reply["warning"] = f"{n_clipped} action values fell outside the training range and were clipped"
            total = (time.perf_counter() - t0) * 1e3
            reply["timing"] = {"decode_ms": (t1 - t0) * 1e3, "queue_ms": queue_ms, "infer_ms": infer_ms,
                               "total_ms": total}
            self._record(total)
            return pack(reply)
        except (ProtocolError, ValueError, TypeError, KeyError) as e:
            text = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
            log.info("bad request: %s", text)
        except Exception as e:  # a failure of the model itself: report it, keep serving
            log.exception("inference failed")
            text = f"internal error: {type(e).__name__}: {e}"
        with self._stats_lock:
            self.errors += 1
        return pack({"error": text, "id": req_id if isinstance(req_id, (int, str)) else None})

    def _infer(self, obs: dict[str, np.ndarray], seed: int | None) -> np.ndarray:
        generator = torch.Generator(device=self.policy.device).manual_seed(seed) if seed is not None else None
        return self.policy.predict_action_chunk(obs, generator).cpu().numpy()

    def _run(self, obs: dict[str, np.ndarray], seed: int | None) -> tuple[np.ndarray, float, float]:
        """(chunk, ms waiting for the inference thread, ms of inference)."""
        t0 = time.perf_counter()
        if not self._looping:  # no inference thread: run here, one at a time
            with self._lock:
                t1 = time.perf_counter()
                chunk = self._infer(obs, seed)
            return chunk, (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs.put((future, obs, seed, t0))
        return future.result()

    def _inference_loop(self) -> None:
        """Serve queued inferences on the calling thread until shutdown."""
        self._looping = True
        future = None
        try:
            while not self._stop.is_set() and not self._interrupted:
                try:
                    future, obs, seed, t_queued = self._jobs.get(timeout=0.05)
                except queue.Empty:
                    continue
                t1 = time.perf_counter()
                try:
                    chunk = self._infer(obs, seed)
                    future.set_result((chunk, (t1 - t_queued) * 1e3, (time.perf_counter() - t1) * 1e3))
                except Exception as e:
                    future.set_exception(e)
        finally:
            self._looping = False
            # answer the inference cut short by a second Ctrl-C, and whatever is queued, rather than leave
            # clients waiting
            unanswered = [future] if future is not None and not future.done() else []
            while not self._jobs.empty():
                unanswered.append(self._jobs.get_nowait()[0])
            for f in unanswered:
                f.set_exception(RuntimeError("the server is shutting down"))

    def _validate(self, request: dict) -> tuple[dict[str, np.ndarray], bool, int | None, bool]:
        c = self.policy.config
        unknown = sorted(str(k) for k in request if k not in REQUEST_KEYS + OPTIONAL_KEYS + ("command",))
        if unknown:
            raise ProtocolError(f"unknown keys {unknown}; a request holds {list(REQUEST_KEYS)} and optionally "
                                f"{list(OPTIONAL_KEYS)}")
        missing = [k for k in REQUEST_KEYS if k not in request]
        if missing:
            raise ProtocolError(f"missing key(s) {missing}; a request holds {list(REQUEST_KEYS)}")
        if "command" in request:
            raise ProtocolError(f"unknown command {request['command']!r}; the only command is 'stats'")
        state, cloud = request[STATE], request[POINT_CLOUD]
        for key, x in ((STATE, state), (POINT_CLOUD, cloud)):
            if not isinstance(x, np.ndarray):
                raise ProtocolError(f"{key!r} must be a numpy array, got {type(x).__name__}")
            if x.dtype not in FLOAT_DTYPES:
                raise ProtocolError(f"{key!r} must be float32 or float64, got {x.dtype}")
            if not np.isfinite(x).all():
                raise ProtocolError(f"{key!r} contains {int((~np.isfinite(x)).sum())} NaN or inf values")
        batched = state.ndim == 3
        if not batched:
            state, cloud = state[None], cloud[None]
        To, Ds = c.n_obs_steps, c.state_dim
        if state.ndim != 3 or state.shape[1:] != (To, Ds):
            raise ProtocolError(f"{STATE!r} must have shape (n_obs_steps={To}, state_dim={Ds}) or (B, {To}, {Ds}), "
                                f"got {request[STATE].shape}")
        B = state.shape[0]
        if not 1 <= B <= self.config.max_batch:
            raise ProtocolError(f"batch size {B} is outside 1..{self.config.max_batch}")
        if cloud.ndim != 4 or cloud.shape[:2] != (B, To) or not 1 <= cloud.shape[2] <= c.n_points \
                or cloud.shape[3] < c.point_channels:
            want = f"(N<={c.n_points}, {c.point_channels})"
            raise ProtocolError(f"{POINT_CLOUD!r} must have shape ({To}, {want[1:]} or (B={B}, {To}, {want[1:]}"
                                f" to match {STATE!r}, got {request[POINT_CLOUD].shape}")
        seed = request.get("seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
            raise ProtocolError(f"'seed' must be a non-negative integer, got {seed!r}")
        clip = request.get("clip", True)
        if not isinstance(clip, bool):
            raise ProtocolError(f"'clip' must be true or false, got {clip!r}")
        obs = {STATE: state.astype(np.float32), POINT_CLOUD: cloud.astype(np.float32)}
        return obs, batched, seed, clip

    def _record(self, total_ms: float) -> None:
        with self._stats_lock:
            self._latency_ms.append(total_ms)
            self.requests += 1
            due = self.config.log_every and self.requests % self.config.log_every == 0
        if due:
            s = self.stats()
            log.info("served %d requests: p50 %.1f ms, p99 %.1f ms", s["requests"], s["p50_ms"], s["p99_ms"])

    def stats(self) -> dict[str, Any]:
        with self._stats_lock:
            lat = np.asarray(self._latency_ms)
            out: dict[str, Any] = {"requests": self.requests, "errors": self.errors}
        if len(lat):
            out.update(p50_ms=float(np.percentile(lat, 50)), p90_ms=float(np.percentile(lat, 90)),
                       p99_ms=float(np.percentile(lat, 99)), mean_ms=float(lat.mean()))
        return out

    def warmup(self, n: int | None = None) -> list[float]:
        """Run n inferences on a mid-range observation; returns their milliseconds."""
        n = self.config.warmup if n is None else n
        c, norm = self.policy.config, self.policy.normalizer
        mid = lambda name: ((getattr(norm, f"{name}_min") + getattr(norm, f"{name}_max")) / 2).cpu().numpy()  # noqa: E731
        state = np.broadcast_to(mid("state"), (1, c.n_obs_steps, c.state_dim)).astype(np.float32)
        cloud = np.broadcast_to(mid("point_cloud"), (1, c.n_obs_steps, c.n_points, c.point_channels)).astype(np.float32)
        return [self._run({STATE: state, POINT_CLOUD: cloud}, None)[2] for _ in range(n)]

    # socket
    def _connection(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            ws.send(pack(self.metadata))
            for message in ws:
                ws.send(self.handle(message))
        except ConnectionClosed as e:
            log.info("connection closed: %s", e)

    def start(self, inference_thread: bool = True) -> "PolicyServer":
        """Listen in background threads and return at once (``port`` is the bound port). Inference runs
        on a thread of its own, or, with ``inference_thread=False``, on whichever connection thread holds
        the lock."""
        from websockets.sync.server import serve

        self._stop.clear()
        # Frames past the protocol's limit are still read up to a hard cap, so that they can be answered
        # with an error; beyond the cap the connection is closed (code 1009).
        self._server = serve(self._connection, self.config.host, self.config.port,
                             max_size=4 * self.config.max_message_bytes + 2**20, compression=None)
        self._thread = threading.Thread(target=self._server.serve_forever, name="policy-server", daemon=True)
        self._thread.start()
        if inference_thread:
            self._inference_thread = threading.Thread(target=self._inference_loop, name="policy-inference", daemon=True)
            self._inference_thread.start()
            while not self._looping and self._inference_thread.is_alive():
                time.sleep(0.001)
        return self

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("the server is not listening; call start()")
        return self._server.socket.getsockname()[1]

    def serve_forever(self, on_ready=None) -> None:
        """Listen, and run every inference on the calling thread, until interrupted (Ctrl-C or SIGTERM).
        ``on_ready(port)`` is called once the socket listens."""
        # Ctrl-C and SIGTERM end the loop between two inferences. A KeyboardInterrupt raised at an arbitrary
        # point could leave the job queue's lock held and hang the shutdown that follows. A second signal,
        # while an inference still runs, raises KeyboardInterrupt there: the way out of a stuck inference.
        def stop(signum, frame) -> None:
            if self._interrupted:
                raise KeyboardInterrupt
            self._interrupted = True

        self._interrupted = False
        on_main = threading.current_thread() is threading.main_thread()
        previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)} if on_main else {}
        self._looping = True  # requests arriving before the loop below starts wait for it
        try:
            self.start(inference_thread=False)
            log.info("serving %s on ws://%s:%d", self.policy.name, self.config.host, self.port)
            if on_ready is not None:
                on_ready(self.port)
            self._inference_loop()
            if self._interrupted:
                log.info("stopping")
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            self.shutdown()

    def shutdown(self) -> None:
        self._stop.set()
        if self._server is not None:
            self._server.shutdown()
            self._thread.join(5)
            self._server = None
        if self._inference_thread is not None:
            self._inference_thread.join(5)
            self._inference_thread = None

    def __enter__(self) -> "PolicyServer":
        return self.start() if self._server is None else self

    def __exit__(self, *exc) -> None:
        self.shutdown()


# -- the client ---------------------------------------------------------------------------------------

class ServerError(RuntimeError):
    """The server answered a request with an error."""


class PolicyClient:
    """A blocking client: ``infer(obs)`` sends one request and returns the reply; ``act(state, cloud)``
    runs a control loop's step (observation history and action queue, as ``Policy.select_action``)."""

    def __init__(self, url: str = "ws://127.0.0.1:8765", timeout: float = 30.0):
        from websockets.sync.client import connect

        self.url, self.timeout = url, timeout
        self._stack = contextlib.ExitStack()
        self._ws = self._stack.enter_context(connect(url, max_size=None, open_timeout=timeout, compression=None))
        self.metadata = unpack(self._ws.recv(timeout=timeout))
        self._next_id = 0
        self.reset()

    def infer(self, obs: dict[str, np.ndarray], seed: int | None = None, clip: bool = True) -> dict[str, Any]:
        """obs: ``observation.state`` (To, Ds) and ``observation.point_cloud`` (To, N, C), optionally batched.
        Returns the reply (``action``, ``clipped``, ``timing``, ...); raises ServerError on an error reply."""
        request: dict[str, Any] = {STATE: np.asarray(obs[STATE]), POINT_CLOUD: np.asarray(obs[POINT_CLOUD]),
                                   "id": self._next_id}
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

    def act(self, state: np.ndarray, point_cloud: np.ndarray, seed: int | None = None) -> np.ndarray:
        """One control step: state (Ds,), point_cloud (N, C) -> the next action (Da,). A new chunk is
        requested when the queue of n_action_steps actions runs out."""
        m = self.metadata
        frame = (np.asarray(state, dtype=np.float32), np.asarray(point_cloud, dtype=np.float32))
        if not self._history:
            self._history.extend([frame] * m["n_obs_steps"])
        self._history.append(frame)
        if not self._queue:
            obs = {STATE: np.stack([h[0] for h in self._history]), POINT_CLOUD: np.stack([h[1] for h in self._history])}
            chunk = self.infer(obs, seed=seed)[ACTION]
            start = m["n_obs_steps"] - 1
            self._queue.extend(chunk[start : start + m["n_action_steps"]])
        return self._queue.popleft()

    def reset(self) -> None:
        """Forget the observation history and queued actions (call at the start of each episode)."""
        self._history: collections.deque = collections.deque(maxlen=self.metadata["n_obs_steps"])
        self._queue: collections.deque = collections.deque()

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
