"""Thin policy client on the openpi wire protocol: numpy, msgpack and websockets only (no torch).

This package imports nothing else from ``pointact`` so it can be vendored into a robot's or
simulator's environment alone::

    from pointact.client import ActionChunkBroker, WebsocketClientPolicy

    policy = WebsocketClientPolicy("127.0.0.1", 8000, api_key=None)
    broker = ActionChunkBroker(policy, replan_every=8)
    action = broker.infer(obs)["actions"]   # (A,) robot units

The observation ``obs`` is the raw one-step dict documented in ``pointact.serve.schema``.
"""

from pointact.client.action_chunk_broker import ActionChunkBroker
from pointact.client.msgpack_numpy import DecodeError, DecodeLimits, Packer, packb, unpackb
from pointact.client.websocket_client_policy import AuthenticationError, ServerError, WebsocketClientPolicy

__all__ = [
    "ActionChunkBroker",
    "AuthenticationError",
    "DecodeError",
    "DecodeLimits",
    "Packer",
    "ServerError",
    "WebsocketClientPolicy",
    "packb",
    "unpackb",
]
