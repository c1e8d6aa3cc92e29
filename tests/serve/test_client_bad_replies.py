"""The client against a real websocket server that answers badly: every malformed metadata frame or
reply is a :class:`ServerError` that says what was wrong, never a crash deep in the decoder or a
reply without actions handed to the robot."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import websockets.sync.server

from pointact.client import ServerError, WebsocketClientPolicy, packb
from tests.serve.tiny_policy import make_observation

GOOD_METADATA = packb({"policy_type": "stand-in", "action_dim": 2})
GOOD_REPLY = packb({"actions": np.zeros((4, 2), np.float32)})


@contextmanager
def _answering(reply: bytes | str, metadata: bytes | str = GOOD_METADATA) -> Iterator[int]:
    """A websocket server on a free port that sends ``metadata`` on connect and answers every
    frame with ``reply``; yields the port."""

    def handler(ws) -> None:
        ws.send(metadata)
        for _ in ws:
            ws.send(reply)

    with websockets.sync.server.serve(handler, "127.0.0.1", 0) as server:
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        try:
            yield server.socket.getsockname()[1]
        finally:
            server.shutdown()
            thread.join(10)


def _client(port: int) -> WebsocketClientPolicy:
    return WebsocketClientPolicy("127.0.0.1", port, wait_timeout_s=10)


@pytest.mark.parametrize(
    ("reply", "message"),
    [
        (b"\xc1\x00garbage", "not msgpack-numpy"),
        (packb([1, 2, 3]), "malformed reply: expected a dict, got list"),
        (packb({"action": np.zeros((4, 2), np.float32)}), r"'actions' must be an array, got no actions \(keys \['action'\]\)"),
        (packb({"actions": [[0.0, 0.0]]}), "'actions' must be an array, got list"),
        (packb({"actions": np.zeros(4, np.float32)}), r"\(H, A\) float array, got dtype float32 shape \(4,\)"),
        (packb({"actions": np.zeros((4, 2), np.int64)}), r"\(H, A\) float array, got dtype int64"),
        (packb({"actions": np.zeros((0, 2), np.float32)}), r"shape \(0, 2\)"),
        (packb({"actions": np.full((4, 2), np.nan, np.float32)}), "holds NaN or inf"),
        (packb({"actions": {b"__ndarray__": True, b"data": b"\x00", b"dtype": b"|O", b"shape": [1]}}),
         "not msgpack-numpy"),
    ],
    ids=["garbage-bytes", "list", "no-actions", "actions-list", "actions-1d", "actions-int", "actions-empty",
         "actions-nan", "object-dtype"],
)
def test_malformed_reply_is_a_server_error_naming_it(reply, message):
    obs = make_observation(np.random.default_rng(0))
    with _answering(reply) as port, _client(port) as client, pytest.raises(ServerError, match=message):
        client.infer(obs)
    with _answering(GOOD_REPLY) as port, _client(port) as client:  # the same process goes on with a good server
        assert client.infer(obs)["actions"].shape == (4, 2)


def test_control_request_needs_an_ack():
    with (_answering(GOOD_REPLY) as port, _client(port) as client,
          pytest.raises(ServerError, match=r"control request: expected \{'__ack__': str\}")):
        client.infer({"__ctrl__": "episode_start"})
    with _answering(packb({"__ack__": "ignored"})) as port, _client(port) as client:
        assert client.infer({"__ctrl__": "episode_start"}) == {"__ack__": "ignored"}


@pytest.mark.parametrize(("metadata", "message"), [
    (b"\xff\xff", "not msgpack-numpy"), (packb([1]), "malformed metadata frame: expected a dict, got list"),
], ids=["garbage", "list"])
def test_malformed_metadata_frame_is_a_server_error(metadata, message):
    with _answering(GOOD_REPLY, metadata=metadata) as port, pytest.raises(ServerError, match=message):
        _client(port)
