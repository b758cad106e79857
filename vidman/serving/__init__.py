"""openpi-compatible websocket policy server and client (docs/METHOD.md section 8)."""

from vidman.serving.client import Client, RemoteHistory, ServerError, make_client
from vidman.serving.protocol import ObservationError, ProtocolError, packb, unpackb, validate_observation
from vidman.serving.server import PolicyServer, ServerConfig, ServerThread, load_policy, serve

__all__ = [
    "Client", "RemoteHistory", "ServerError", "make_client",
    "ObservationError", "ProtocolError", "packb", "unpackb", "validate_observation",
    "PolicyServer", "ServerConfig", "ServerThread", "load_policy", "serve",
]
