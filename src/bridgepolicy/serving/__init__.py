"""A policy server for a robot's control loop: observations in, action chunks out, over WebSocket.

    bridgepolicy serve RUN_OR_CHECKPOINT --host 127.0.0.1 --port 8765 --warmup 3

Three modules, one job each: ``protocol`` (the messages: packing, validation through the policy's own
checks, the replies; no sockets, no threads), ``server`` (one inference queue behind a WebSocket listener,
and the signal handling of a serving process) and ``client`` (``PolicyClient``: ``infer`` and a control
loop's ``act``).
"""

from bridgepolicy.serving.client import PolicyClient, ServerError
from bridgepolicy.serving.protocol import ProtocolError, pack, unpack
from bridgepolicy.serving.server import PolicyServer, ServerConfig

__all__ = ["PolicyClient", "PolicyServer", "ProtocolError", "ServerConfig", "ServerError", "pack", "unpack"]
