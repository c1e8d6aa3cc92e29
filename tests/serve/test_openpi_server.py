"""``pointact_client`` against openpi's own server (PyPI ``openpi-server``, in ``.venv-openpi``) hosting a
plain openpi ``BasePolicy``: ``infer``, ``reset``, both chunk brokers and ``run_episode`` work with a
server that knows nothing of pointact's control messages; the client sends them only to a server whose
metadata advertises them (``pointact serve``'s does).
"""

from __future__ import annotations

import socket
import subprocess

import numpy as np
import pytest

from pointact_client import ActionChunkBroker, AsyncChunkBroker, AsyncConfig, WebsocketClientPolicy
from pointact_client.runtime import run_episode
from tests.conftest import TESTS_DIR
from tests.side_envs import OPENPI_ENV, side_python

H, A = 5, 3  # the script's policy: actions[h, a] = state[a] + 10 h


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def openpi_server():
    python = side_python(OPENPI_ENV)
    port = _free_port()
    proc = subprocess.Popen([str(python), str(TESTS_DIR / "serve" / "_openpi_server_script.py"), str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _chunk(state) -> np.ndarray:
    return np.asarray(state, np.float32)[None, :A] + 10.0 * np.arange(H, dtype=np.float32)[:, None]


def _obs(t: float) -> dict:
    return {"state": np.array([t, 2 * t, -t, 7.0], np.float32), "instruction": "reach"}


class CountingEnv:
    """A deterministic environment: the state counts steps; success after ``n`` steps."""

    def __init__(self, n: int = 6):
        self.n, self.t = n, 0

    def reset(self, seed=None):
        self.t = 0
        return _obs(0.0), {}

    def step(self, action):
        self.t += 1
        return _obs(float(self.t)), 0.0, self.t >= self.n, False, {"success": self.t >= self.n}


def test_infer_and_reset_against_openpis_server(openpi_server):
    with WebsocketClientPolicy("127.0.0.1", openpi_server, wait_timeout_s=60) as client:
        assert client.get_server_metadata() == {"policy": "openpi-state-policy", "action_horizon": H}
        np.testing.assert_array_equal(client.infer(_obs(1.0))["actions"], _chunk(_obs(1.0)["state"]))
        client.reset()  # openpi's server has no reset: nothing is sent, the connection stays usable
        reply = client.infer(_obs(2.0))
        np.testing.assert_array_equal(reply["actions"], _chunk(_obs(2.0)["state"]))
        assert "infer_ms" in reply["server_timing"]
        assert not client.supports("reset")


def test_chunk_brokers_and_run_episode_against_openpis_server(openpi_server):
    with WebsocketClientPolicy("127.0.0.1", openpi_server, wait_timeout_s=60) as client:
        broker = ActionChunkBroker(client, replan_every=2)
        out = [broker.infer(_obs(t)) for t in (0.0, 1.0, 2.0)]
        np.testing.assert_array_equal(out[1]["actions"], _chunk(_obs(0.0)["state"])[1])  # row 1 of the first chunk
        np.testing.assert_array_equal(out[2]["actions"], _chunk(_obs(2.0)["state"])[0])  # a new chunk at step 2
        broker.reset()
        with AsyncChunkBroker(client, AsyncConfig(request_at=2, overlap="switch")) as abroker:
            abroker.reset()
            first = abroker.infer(_obs(0.0))
            np.testing.assert_array_equal(first["actions"], _chunk(_obs(0.0)["state"])[0])
            for t in range(1, 6):
                assert np.isfinite(abroker.infer(_obs(float(t)))["actions"]).all()
            assert abroker.stats["requests"] >= 2 and abroker.stats["discarded_mismatched"] == 0
            abroker.reset()  # a new episode: the first action is row 0 of a chunk for its own observation
            np.testing.assert_array_equal(abroker.infer(_obs(9.0))["actions"], _chunk(_obs(9.0)["state"])[0])
        sync = run_episode(client, CountingEnv(), replan_every=3, max_steps=10)
        assert sync["success"] and sync["steps"] == 6 and sync["requests"] == 2
        # steps 0-2 replay the chunk of state 0, steps 3-5 the chunk of state 3
        want = np.concatenate([_chunk(_obs(0.0)["state"])[:3], _chunk(_obs(3.0)["state"])[:3]])
        np.testing.assert_array_equal(sync["actions"], want)
        asynchronous = run_episode(client, CountingEnv(), replan_every=3, max_steps=10,
                                   async_config=AsyncConfig(request_at=2))
        assert asynchronous["success"] and asynchronous["steps"] == 6 and asynchronous["requests"] >= 2
        np.testing.assert_array_equal(client.infer(_obs(4.0))["actions"], _chunk(_obs(4.0)["state"]))


def test_pointact_serve_advertises_the_reset_control():
    from pointact.serve import PolicyServer
    from tests.serve.tiny_policy import make_tiny_runner

    meta = PolicyServer(make_tiny_runner()).metadata
    assert "reset" in meta["pointact_extensions"]
