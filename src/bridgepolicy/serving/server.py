"""The policy server: connections in threads, every inference through one queue on one thread.

``PolicyServer.handle(message) -> reply`` answers a frame (it needs no socket); ``start()`` listens in the
background and runs the inference queue on a thread of its own; ``serve_forever()`` runs that queue on the
calling thread until Ctrl-C or SIGTERM (what ``bridgepolicy serve`` does). Keeping torch's work on one
thread matters on small CPUs: once a thread has run torch's OpenMP pool, a second thread's pool competes
with its spinning workers (on two cores, a cpu-preset inference measured 38 ms on the thread that built
the model and 115 ms on another).
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import queue
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, ClassVar

import numpy as np
import torch

from bridgepolicy.configs import Range, validate
from bridgepolicy.keys import IMAGE, POINT_CLOUD, STATE
from bridgepolicy.policies.base import Policy
from bridgepolicy.serving.protocol import (
    STATS_COMMAND, ProtocolError, action_range, action_reply, error_reply, metadata, pack, parse,
)

log = logging.getLogger("bridgepolicy.serve")


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8765  # 0 picks a free port (see PolicyServer.port)
    max_message_bytes: int = 16 * 2**20  # larger requests get an error reply
    max_batch: int = 64
    warmup: int = 0  # inferences run at start so the first real request is not slow
    log_every: int = 100  # log the latency percentiles every this many requests (0: never)

    LIMITS: ClassVar[dict[str, Range]] = {"port": Range(0, 65535), "max_message_bytes": Range(1),
                                          "max_batch": Range(1), "warmup": Range(0), "log_every": Range(0)}

    def __post_init__(self) -> None:
        validate(self)


class LatencyStats:
    """The server's own milliseconds per request (the last 10,000) and its counts; thread-safe."""

    def __init__(self, log_every: int = 0):
        self.log_every = log_every
        self._lock = threading.Lock()
        self._ms: collections.deque = collections.deque(maxlen=10_000)
        self.requests = self.errors = 0

    def record(self, total_ms: float) -> None:
        with self._lock:
            self._ms.append(total_ms)
            self.requests += 1
            due = self.log_every and self.requests % self.log_every == 0
        if due:
            s = self.summary()
            log.info("served %d requests: p50 %.1f ms, p99 %.1f ms", s["requests"], s["p50_ms"], s["p99_ms"])

    def error(self) -> None:
        with self._lock:
            self.errors += 1

    def summary(self) -> dict[str, Any]:
        with self._lock:
            lat = np.asarray(self._ms)
            out: dict[str, Any] = {"requests": self.requests, "errors": self.errors}
        if len(lat):
            out.update(p50_ms=float(np.percentile(lat, 50)), p90_ms=float(np.percentile(lat, 90)),
                       p99_ms=float(np.percentile(lat, 99)), mean_ms=float(lat.mean()))
        return out


class PolicyServer:
    """Serves one policy. Requests from any number of connections wait in one queue; whichever thread
    runs ``run_inferences`` answers them one at a time (one model in memory)."""

    def __init__(self, policy: Policy, config: ServerConfig | None = None):
        self.policy = policy.eval()
        self.config = config or ServerConfig()
        self.action_low, self.action_high = action_range(policy)
        self.metadata = metadata(policy, self.config.max_message_bytes, self.config.max_batch)
        self.latency = LatencyStats(self.config.log_every)
        self._jobs: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._running = threading.Event()  # set while a thread serves the queue
        self._server = None
        self._threads: list[threading.Thread] = []

    # -- the protocol, on whichever connection thread received the frame ------------------------------
    def handle(self, message: bytes | str) -> bytes:
        """One request frame -> one reply frame (never raises for bad input)."""
        t0 = time.perf_counter()
        req_id = None
        try:
            request = parse(message, self.policy, self.config.max_message_bytes, self.config.max_batch)
            req_id = request.id
            if request.command == STATS_COMMAND:
                return pack({"stats": self.stats(), "id": req_id})
            t1 = time.perf_counter()
            chunk, queue_ms, infer_ms = self.submit(request.obs, request.seed)
            timing = {"decode_ms": (t1 - t0) * 1e3, "queue_ms": queue_ms, "infer_ms": infer_ms}
            reply = action_reply(chunk, request, self.action_low, self.action_high, timing)
            timing["total_ms"] = (time.perf_counter() - t0) * 1e3
            self.latency.record(timing["total_ms"])
            return pack(reply)
        except (ProtocolError, ValueError, TypeError, KeyError) as e:
            text = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
            log.info("bad request: %s", text)
        except Exception as e:  # a failure of the model itself: report it, keep serving
            log.exception("inference failed")
            text = f"internal error: {type(e).__name__}: {e}"
        self.latency.error()
        return pack(error_reply(text, req_id))

    def stats(self) -> dict[str, Any]:
        return self.latency.summary()

    # -- the one inference path -----------------------------------------------------------------------
    def infer(self, obs: dict[str, np.ndarray], seed: int | None) -> np.ndarray:
        """The policy's chunk (B, H, Da) for a checked observation, in the data's units."""
        generator = torch.Generator(device=self.policy.device).manual_seed(seed) if seed is not None else None
        return self.policy.predict_action_chunk(obs, generator).cpu().numpy()

    def submit(self, obs: dict[str, np.ndarray], seed: int | None) -> tuple[np.ndarray, float, float]:
        """Queue one inference and wait for it: (chunk, ms waiting in the queue, ms of inference)."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs.put((future, obs, seed, time.perf_counter()))
        return future.result()

    def run_inferences(self) -> None:
        """Answer queued inferences on the calling thread until ``stop()``; then fail what is left."""
        self._running.set()
        future = None
        try:
            while not self._stop.is_set():
                try:
                    future, obs, seed, t_queued = self._jobs.get(timeout=0.05)
                except queue.Empty:
                    continue
                t1 = time.perf_counter()
                try:
                    chunk = self.infer(obs, seed)
                    future.set_result((chunk, (t1 - t_queued) * 1e3, (time.perf_counter() - t1) * 1e3))
                except Exception as e:
                    future.set_exception(e)
        finally:
            self._running.clear()
            # the inference cut short by a second Ctrl-C, and whatever is queued: answer rather than leave
            # clients waiting
            unanswered = [future] if future is not None and not future.done() else []
            while not self._jobs.empty():
                unanswered.append(self._jobs.get_nowait()[0])
            for f in unanswered:
                f.set_exception(RuntimeError("the server is shutting down"))

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    @property
    def running(self) -> bool:
        """Whether a thread is serving the inference queue now."""
        return self._running.is_set()

    def stop(self) -> None:
        """Ask the inference queue to stop after the inference in progress."""
        self._stop.set()

    def warmup(self, n: int | None = None) -> list[float]:
        """Run n inferences on a mid-range observation on the calling thread; returns their milliseconds."""
        n = self.config.warmup if n is None else n
        c, norm = self.policy.config, self.policy.normalizer
        mid = lambda name: ((getattr(norm, f"{name}_min") + getattr(norm, f"{name}_max")) / 2).cpu().numpy()  # noqa: E731
        obs = {STATE: np.broadcast_to(mid("state"), (1, c.n_obs_steps, c.state_dim)).astype(np.float32)}
        if POINT_CLOUD in self.policy.observation_keys:
            obs[POINT_CLOUD] = np.broadcast_to(mid("point_cloud"), (1, c.n_obs_steps, c.n_points, c.point_channels)
                                               ).astype(np.float32)
        if IMAGE in self.policy.observation_keys:  # a mid-grey image
            obs[IMAGE] = np.full((1, c.n_obs_steps, *c.image_encoder.image_size, 3), 128, np.float32)
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            self.infer(obs, None)
            times.append((time.perf_counter() - t0) * 1e3)
        return times

    # -- the socket -----------------------------------------------------------------------------------
    def _connection(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            ws.send(pack(self.metadata))
            for message in ws:
                ws.send(self.handle(message))
        except ConnectionClosed as e:
            log.info("connection closed: %s", e)

    def listen(self) -> "PolicyServer":
        """Accept connections on background threads (``port`` is the bound port); inference waits for
        ``run_inferences``."""
        from websockets.sync.server import serve

        self._stop.clear()
        # Frames past the protocol's limit are still read up to a hard cap, so that they can be answered
        # with an error; beyond the cap the connection is closed (code 1009).
        host, port = self.config.host, self.config.port
        try:
            self._server = serve(self._connection, host, port,
                                 max_size=4 * self.config.max_message_bytes + 2**20, compression=None)
        except OSError as e:  # a port in use, an address this machine does not have, a name it cannot resolve
            raise OSError(e.errno, f"cannot listen on {host}:{port}: {e.strerror or e}") from None
        self._spawn(self._server.serve_forever, "policy-server")
        return self

    def start(self) -> "PolicyServer":
        """Listen, and run the inference queue on a thread of its own; returns at once."""
        self.listen()
        self._spawn(self.run_inferences, "policy-inference")
        self._running.wait(5)
        return self

    def serve_forever(self, on_ready: Callable[[int], None] | None = None) -> None:
        """Listen, and run every inference on the calling thread until Ctrl-C or SIGTERM (see
        ``stop_on_signals``). ``on_ready(port)`` is called once the socket listens."""
        with stop_on_signals(self):
            try:
                self.listen()
                log.info("serving %s on ws://%s:%d", self.policy.name, self.config.host, self.port)
                if on_ready is not None:
                    on_ready(self.port)
                self.run_inferences()
                log.info("stopping")
            finally:
                self.shutdown()

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("the server is not listening; call start()")
        return self._server.socket.getsockname()[1]

    def shutdown(self) -> None:
        self.stop()
        if self._server is not None:
            self._server.shutdown()
            self._server = None
        for thread in self._threads:
            thread.join(5)
        self._threads = []

    def __enter__(self) -> "PolicyServer":
        return self.start() if self._server is None else self

    def __exit__(self, *exc) -> None:
        self.shutdown()


class stop_on_signals:
    """While active (on the main thread), Ctrl-C and SIGTERM stop the server between two inferences: a
    KeyboardInterrupt raised at an arbitrary point could leave the job queue's lock held and hang the
    shutdown that follows. A second signal, while an inference still runs, raises KeyboardInterrupt there:
    the way out of a stuck inference (Python runs the handler on the main thread between bytecodes: two
    signals that arrive before it runs Python again, as inside one long native call, count as one). The
    previous handlers come back on exit."""

    def __init__(self, server: PolicyServer):
        self.server = server
        self.previous: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        if self.server.stopping:
            raise KeyboardInterrupt
        self.server.stop()

    def __enter__(self) -> "stop_on_signals":
        if threading.current_thread() is threading.main_thread():
            self.previous = {sig: signal.signal(sig, self._handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
