"""AsyncChunkBroker against a real websocket server in this process (the openpi protocol, no torch).

The server's chunk for an observation taken at step ``t`` is ``rows[j] = t + j + offset`` (the
action meant for step ``t + j`` is that step's number), so a correctly latency-compensated
execution yields ``action == step`` whatever the delays, and ``offset`` tells the chunks apart.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from pointact_client import (
    AsyncChunkBroker,
    AsyncConfig,
    WebsocketClientPolicy,
    packb,
    unpackb,
)

H = 8


class ToyServer:
    """Serves ``rows[j] = t + j + 0.001 * request_id`` after ``delay_s``; ``id_shift`` corrupts the echoed id."""

    def __init__(self, delay_s: float = 0.0, id_shift: int = 0, echo: bool = True):
        from websockets.sync.server import serve

        self.delay_s, self.id_shift, self.echo = delay_s, id_shift, echo
        self._server = serve(self._handle, "127.0.0.1", 0, compression=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def _handle(self, ws) -> None:
        ws.send(packb({"policy_type": "toy", "action_dim": 1, "chunk_size": H, "n_action_steps": 4}))
        for frame in ws:
            obs = unpackb(frame)
            if "__ctrl__" in obs:
                ws.send(packb({"__ack__": "reset"}))
                continue
            time.sleep(self.delay_s)
            rid = obs.get("request_id", 0)  # the synchronous broker sends none
            rows = (float(obs["t"]) + np.arange(H) + 0.001 * rid).astype(np.float32)[:, None]
            reply = {"actions": rows}
            if self.echo:
                reply["request_id"] = rid + self.id_shift
            ws.send(packb(reply))

    def close(self) -> None:
        self._server.shutdown()
        self._thread.join(5)


@pytest.fixture
def server(request):
    srv = ToyServer(**getattr(request, "param", {}))
    yield srv
    srv.close()


def _run(broker: AsyncChunkBroker, steps: int, period_s: float, t0: int = 0) -> list[dict]:
    out = []
    for t in range(t0, t0 + steps):
        start = time.perf_counter()
        out.append({**broker.infer({"t": np.int64(t)}), "t": t})
        time.sleep(max(period_s - (time.perf_counter() - start), 0.0))
    return out


@pytest.mark.parametrize("server", [{"delay_s": 0.05}], indirect=True)
def test_next_chunk_arrives_while_the_current_one_executes(server):
    policy = WebsocketClientPolicy("127.0.0.1", server.port)
    with AsyncChunkBroker(policy, AsyncConfig(request_at=2)) as broker:
        out = _run(broker, 24, period_s=0.02)
    steps = np.array([o["t"] for o in out])
    np.testing.assert_allclose(np.floor([o["actions"][0] for o in out]), steps)  # latency compensated
    assert out[0]["waited_s"] > 0.03  # the very first chunk is waited for ...
    assert sum(o["waited_s"] for o in out[1:]) == 0.0  # ... then every round trip is hidden
    later = [o for o in out if o["replanned"]][1:]
    assert later and all(o["chunk_step"] >= 2 for o in later)  # taken up mid-flight, from the right row
    assert broker.stats["holds"] == 0 and broker.stats["discarded_mismatched"] == 0


@pytest.mark.parametrize("server", [{"delay_s": 0.15}], indirect=True)
def test_staleness_bound_holds_the_robot_instead_of_executing_old_rows(server):
    policy = WebsocketClientPolicy("127.0.0.1", server.port)
    with AsyncChunkBroker(policy, AsyncConfig(request_at=1, max_staleness=3)) as broker:
        out = _run(broker, 16, period_s=0.02)
    assert max(o["chunk_step"] for o in out) <= 3
    assert broker.stats["holds"] > 0
    np.testing.assert_allclose(np.floor([o["actions"][0] for o in out]), [o["t"] for o in out])


@pytest.mark.parametrize("server", [{"delay_s": 0.03}], indirect=True)
def test_blend_mixes_the_overlap_with_the_configured_weights(server):
    weights = (0.2, 0.6)
    policy = WebsocketClientPolicy("127.0.0.1", server.port)
    with AsyncChunkBroker(policy, AsyncConfig(request_at=3, overlap="blend", blend_weights=weights)) as broker:
        out = _run(broker, 20, period_s=0.02)
    ids = [float(o["actions"][0] - o["t"]) * 1000 for o in out]  # the id-coded fractional part
    switch = next(i for i, o in enumerate(out) if o["replanned"] and i > 0)
    new, old = out[switch]["request_id"], out[switch - 1]["request_id"]
    old_origin = out[switch - 1]["t"] - out[switch - 1]["chunk_step"]
    blended = 0
    for k in range(len(weights) + 1):
        i = switch + k
        if out[i]["request_id"] != new:
            break  # the next chunk already came
        if k < len(weights) and out[i]["t"] - old_origin < H:  # both chunks have a row: a = w new + (1 - w) old
            assert ids[i] == pytest.approx(weights[k] * new + (1 - weights[k]) * old, abs=2e-2)
            blended += 1
        else:
            assert ids[i] == pytest.approx(new, abs=2e-2)
    assert blended >= 1


@pytest.mark.parametrize("server", [{"delay_s": 0.1}], indirect=True)
def test_a_reply_abandoned_on_reset_is_detected_and_never_executed(server):
    policy = WebsocketClientPolicy("127.0.0.1", server.port)
    with AsyncChunkBroker(policy, AsyncConfig(request_at=0)) as broker:
        first = broker.infer({"t": np.int64(0)})  # chunk 1; request 2 goes out at once (request_at=0)
        assert first["request_id"] == 1
        broker.reset()  # request 2 is still in flight
        out = broker.infer({"t": np.int64(1000)})  # new episode: request 3
    assert out["request_id"] == 3 and np.floor(out["actions"][0]) == 1000
    assert broker.stats["discarded_mismatched"] == 1


@pytest.mark.parametrize("server", [{"id_shift": -1}], indirect=True)
def test_replies_with_the_wrong_id_are_never_executed(server):
    policy = WebsocketClientPolicy("127.0.0.1", server.port)
    with AsyncChunkBroker(policy, AsyncConfig(request_at=2, reply_timeout_s=0.5)) as broker:
        with pytest.raises(TimeoutError, match="no reply to request 1"):
            broker.infer({"t": np.int64(0)})
        assert broker.stats["discarded_mismatched"] == 1


@pytest.mark.parametrize("server", [{"echo": False}], indirect=True)
def test_a_server_that_does_not_echo_ids_is_paired_by_round_trip(server):
    """openpi's own server echoes no ``request_id``: each reply is the answer to the round trip that brought it."""
    policy = WebsocketClientPolicy("127.0.0.1", server.port)
    with AsyncChunkBroker(policy, AsyncConfig(request_at=2)) as broker:
        out = [broker.infer({"t": np.int64(t)}) for t in range(12)]
    np.testing.assert_array_equal(np.floor([o["actions"][0] for o in out]), np.arange(12))
    assert broker.stats["requests"] >= 2 and broker.stats["discarded_mismatched"] == 0


def test_config_is_validated():
    with pytest.raises(ValueError, match="overlap"):
        AsyncConfig(overlap="average")
    with pytest.raises(ValueError, match=r"blend_weights must lie in \[0, 1\]"):
        AsyncConfig(blend_weights=(1.5,))
    with pytest.raises(ValueError, match="request_at"):
        AsyncConfig(request_at=-1)


class _CountingEnv:
    """obs = {"t": step, "state": [t]}; succeeds once step 12 is reached."""

    def reset(self, seed=None):
        self.t = 0
        return {"t": np.int64(0), "state": np.zeros(1, np.float32)}, {}

    def step(self, action):
        self.t += 1
        obs = {"t": np.int64(self.t), "state": np.full(1, self.t, np.float32)}
        return obs, 0.0, self.t >= 12, False, {"success": self.t >= 12}


@pytest.mark.parametrize("server", [{"delay_s": 0.04}], indirect=True)
def test_run_episode_sync_waits_and_async_overlaps(server):
    from pointact_client.runtime import mean_squared_jerk, run_episode

    policy = WebsocketClientPolicy("127.0.0.1", server.port)
    sync = run_episode(policy, _CountingEnv(), replan_every=4, max_steps=20, control_period_s=0.02)
    asyn = run_episode(policy, _CountingEnv(), replan_every=4, max_steps=20, control_period_s=0.02,
                       async_config=AsyncConfig(request_at=2))
    for res in (sync, asyn):
        assert res["success"] and res["steps"] == 12 and res["states"].shape == (13, 1)
        np.testing.assert_allclose(np.floor(res["actions"][:, 0]), np.arange(12))  # the action meant for each step
    assert sync["requests"] == 3 and sync["wait_s"] > 3 * 0.03
    assert asyn["wait_s"] < sync["wait_s"] / 2 and asyn["stats"]["discarded_mismatched"] == 0
    assert mean_squared_jerk(np.arange(10.0)[:, None] ** 2) == 0.0  # a constant-acceleration path has no jerk
    assert mean_squared_jerk(np.arange(10.0)[:, None] ** 3) == pytest.approx(36.0)
