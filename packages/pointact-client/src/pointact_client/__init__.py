"""Client of the pointact policy server (openpi wire protocol): numpy, msgpack and websockets only.

Installs without torch or pointact (``pip install ./packages/pointact-client``), so it fits beside a
robot stack that pins its own torch (LeRobot's)::

    from pointact_client import ActionChunkBroker, WebsocketClientPolicy

    policy = WebsocketClientPolicy("127.0.0.1", 8000, api_key=None)
    broker = ActionChunkBroker(policy, replan_every=8)
    action = broker.infer(obs)["actions"]   # (A,) robot units

The observation ``obs`` is the raw one-step dict documented in ``pointact.serve.schema`` (images,
depths, K_cam, T_world_cam, state, instruction). Inside pointact the same modules are
``pointact.client``.
"""

from pointact_client import (
    action_chunk_broker,
    async_runtime,
    msgpack_numpy,
    runtime,
    websocket_client_policy,
)
from pointact_client.action_chunk_broker import ActionChunkBroker
from pointact_client.async_runtime import AsyncChunkBroker, AsyncConfig
from pointact_client.msgpack_numpy import DecodeError, DecodeLimits, Packer, packb, unpackb
from pointact_client.websocket_client_policy import AuthenticationError, ServerError, WebsocketClientPolicy

__version__ = "0.1.0"

#: submodules that ``pointact.client.<name>`` aliases.
SUBMODULES = ("action_chunk_broker", "async_runtime", "msgpack_numpy", "runtime", "websocket_client_policy")

__all__ = [
    "ActionChunkBroker",
    "AsyncChunkBroker",
    "AsyncConfig",
    "AuthenticationError",
    "DecodeError",
    "DecodeLimits",
    "Packer",
    "ServerError",
    "WebsocketClientPolicy",
    "action_chunk_broker",
    "async_runtime",
    "msgpack_numpy",
    "packb",
    "runtime",
    "unpackb",
    "websocket_client_policy",
]
