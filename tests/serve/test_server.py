"""A real server process on 127.0.0.1 and the real client: transport behaviour on a small torch policy."""

from __future__ import annotations

import http.client
import re
import signal
import threading
import time

import numpy as np
import pytest
import websockets.sync.client

from pointact.client import AuthenticationError, ServerError, WebsocketClientPolicy, packb, unpackb
from pointact.serve import PROTOCOL, validate_observation
from pointact.serve.process import ServerProcess, python_module_argv
from tests.conftest import REPO_ROOT
from tests.serve.tiny_policy import A, H, make_observation, make_tiny_runner

MAX_FRAME = 256 * 1024
API_KEY = "test-key-0123456789"


def _server(*args: str) -> ServerProcess:
    return ServerProcess(python_module_argv("tests.serve.tiny_policy", "--port", "0", *args), ready_timeout_s=60, cwd=REPO_ROOT)


MAX_PIXELS = 4000  # one 32 x 40 camera is 1280 pixels


@pytest.fixture(scope="module")
def server():
    with _server("--max-frame-bytes", str(MAX_FRAME), "--max-pixels", str(MAX_PIXELS)) as srv:
        yield srv


@pytest.fixture(scope="module")
def runner():
    return make_tiny_runner()


def _client(srv: ServerProcess, **kw) -> WebsocketClientPolicy:
    return WebsocketClientPolicy("127.0.0.1", srv.port, wait_timeout_s=10, **kw)


def _expected(runner, obs: dict) -> np.ndarray:
    return runner.infer(validate_observation(obs, runner.spec))["actions"]


def test_metadata_frame_comes_first(server):
    with _client(server) as client:
        meta = client.get_server_metadata()
    assert meta["protocol"] == PROTOCOL
    assert (meta["policy_type"], meta["action_dim"], meta["chunk_size"], meta["n_action_steps"]) == ("tiny_mlp", A, H, 2)
    assert meta["observation_schema"]["images"]["cameras"] == ["front"]
    assert meta["max_frame_bytes"] == MAX_FRAME


def test_served_predictions_equal_in_process(server, runner):
    rng = np.random.default_rng(0)
    with _client(server) as client:
        for use_points in (False, True, False):
            obs = make_observation(rng, use_points=use_points)
            reply = client.infer(obs)
            assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (H, A)
            np.testing.assert_allclose(reply["actions"], _expected(runner, obs), rtol=1e-5, atol=1e-6)
            assert reply["server_timing"]["infer_ms"] > 0
            assert "predict_ms" in reply["policy_timing"]
        second = client.infer(obs)
        assert "prev_total_ms" in second["server_timing"]
        assert client.infer({**obs, "__ctrl__": "reset"}) == {"__ack__": "reset"}


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda o: o.pop("state"), "missing key 'state'"),
        (lambda o: o["images"].__setitem__("front", o["images"]["front"].astype(np.float32)), "must be uint8"),
        (lambda o: o.__setitem__("state", np.zeros(9, np.float32)), r"must have shape \(5,\), got \(9,\)"),
    ],
    ids=["missing-key", "wrong-dtype", "wrong-shape"],
)
def test_malformed_request_gets_error_frame_and_server_keeps_serving(server, runner, mutate, message):
    rng = np.random.default_rng(1)
    bad = make_observation(rng)
    mutate(bad)
    with _client(server) as client:
        with pytest.raises(ServerError, match=message):
            client.infer(bad)
        with pytest.raises(ServerError, match="closed"):  # as openpi: the connection is closed after an error
            client.infer(make_observation(rng))
    good = make_observation(rng)
    with _client(server) as client:
        np.testing.assert_allclose(client.infer(good)["actions"], _expected(runner, good), rtol=1e-5, atol=1e-6)


def _set(fn, use_points: bool = False):
    return use_points, fn


def _depths(value: float):
    return _set(lambda o: o["depths"].__setitem__("front", np.full((32, 40), value, np.float32)))


def _send_raw(srv: ServerProcess, obs: dict) -> tuple[str | bytes, int | None]:
    """Send one observation on a raw socket; (first answer frame, close code or None if still open)."""
    with websockets.sync.client.connect(f"ws://127.0.0.1:{srv.port}", proxy=None) as ws:
        unpackb(ws.recv(timeout=10))
        ws.send(packb(obs))
        answer = ws.recv(timeout=20)
        try:
            ws.recv(timeout=10)
        except websockets.exceptions.ConnectionClosed as closed:
            return answer, closed.rcvd.code if closed.rcvd else None
        return answer, None


@pytest.mark.parametrize(
    ("case", "message"),
    [
        # finite but extreme values: before the fix the model overflowed and NaN actions were sent
        (_set(lambda o: o["points"].__setitem__((slice(None), slice(0, 3)), 1e30), True), r"xyz_world\) holds values up to 1e\+30 m"),
        (_set(lambda o: o["points"].__setitem__((slice(None), slice(3, 6)), 3e38), True), r"rgb\) must be in \[0, 1\]"),
        (_set(lambda o: o.__setitem__("state", np.full(5, 1e30, np.float32))), r"obs\['state'\] holds values up to 1e\+30"),
        (_set(lambda o: o["T_world_cam"]["front"].__setitem__((0, 3), 1e9)), "camera position"),
        # client mistakes that used to surface as internal errors (1011 + traceback)
        (_set(lambda o: o.__setitem__("instruction", b"\xff\xfe push")), "not valid UTF-8"),
        (_set(lambda o: o.update(instruction=np.array(["a", "b"]), prompt=np.array(["a", "b"]))), "must be a string, got ndarray"),
        (_depths(0.0), "no valid pixel"),
        (_depths(np.nan), "no valid pixel"),
        (_set(lambda o: o["K_cam"].__setitem__("front", np.zeros((3, 3), np.float32))), "must be OpenCV intrinsics"),
        (_set(lambda o: o["T_world_cam"]["front"].__setitem__((0, 0), 5.0)), "orthonormal rotation"),
        # one request's work is bounded: 60 x 80 = 4800 pixels > --max-pixels 4000
        (_set(lambda o: o["images"].__setitem__("front", np.zeros((60, 80, 3), np.uint8)) or o["depths"].__setitem__(
            "front", np.ones((60, 80), np.float32))), "at most 4000 pixels"),
    ],
    ids=["points-1e30", "rgb-3e38", "state-1e30", "camera-1e9", "bytes-not-utf8", "instruction-prompt-arrays",
         "zero-depth", "nan-depth", "zero-K", "non-rigid-T", "too-many-pixels"],
)
def test_client_mistakes_get_invalid_request_1007_not_internal_error(server, runner, case, message):
    use_points, mutate = case
    rng = np.random.default_rng(11)
    bad = make_observation(rng, use_points=use_points)
    mutate(bad)
    answer, code = _send_raw(server, bad)
    assert isinstance(answer, str), "the server sent a reply (actions) to a bad request"
    assert answer.startswith("invalid request:") and "Traceback" not in answer, answer
    assert re.search(message, answer), answer
    assert code == 1007
    good = make_observation(rng)
    with _client(server) as client:
        np.testing.assert_allclose(client.infer(good)["actions"], _expected(runner, good), rtol=1e-5, atol=1e-6)


def test_non_finite_actions_are_never_sent(server, runner):
    rng = np.random.default_rng(12)
    answer, code = _send_raw(server, make_observation(rng, instruction="nan: the model diverges here"))
    assert isinstance(answer, str) and "non-finite actions" in answer and "Traceback" not in answer, answer
    assert code == 1011
    good = make_observation(rng)
    with _client(server) as client:
        np.testing.assert_allclose(client.infer(good)["actions"], _expected(runner, good), rtol=1e-5, atol=1e-6)


def test_error_frame_is_text_then_close_on_raw_socket(server):
    with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", proxy=None) as ws:
        unpackb(ws.recv(timeout=10))
        ws.send(b"\x92\x01\x02")  # msgpack list [1, 2]: not an observation
        msg = ws.recv(timeout=10)
        assert isinstance(msg, str) and "must be a dict" in msg
        with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd.code == 1007


def test_internal_error_sends_traceback_closes_1011_and_server_keeps_serving(server, runner):
    rng = np.random.default_rng(9)
    with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", proxy=None) as ws:
        unpackb(ws.recv(timeout=10))
        ws.send(packb(make_observation(rng, instruction="fail please")))
        msg = ws.recv(timeout=10)
        assert isinstance(msg, str) and "Traceback" in msg and "tiny policy failed on purpose" in msg
        with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd.code == 1011
    obs = make_observation(rng)
    with _client(server) as client:
        np.testing.assert_allclose(client.infer(obs)["actions"], _expected(runner, obs), rtol=1e-5, atol=1e-6)


def test_text_frame_is_refused_1007_and_server_keeps_serving(server, runner):
    with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", proxy=None) as ws:
        unpackb(ws.recv(timeout=10))
        ws.send('{"state": [0, 0, 0, 0, 0]}')  # JSON in a text frame, as a hand-written client might send
        msg = ws.recv(timeout=10)
        assert isinstance(msg, str) and msg.startswith("invalid request:") and "binary msgpack" in msg, msg
        assert "Traceback" not in msg
        with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd.code == 1007
    assert server.alive()
    obs = make_observation(np.random.default_rng(15))
    with _client(server) as client:
        np.testing.assert_allclose(client.infer(obs)["actions"], _expected(runner, obs), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("request_id", [True, 1.5, [1], {"id": 1}, "r" * 65],
                         ids=["bool", "float", "list", "dict", "65-characters"])
def test_invalid_request_id_is_refused_1007_valid_ones_are_echoed(server, runner, request_id):
    rng = np.random.default_rng(16)
    answer, code = _send_raw(server, {**make_observation(rng), "request_id": request_id})
    assert isinstance(answer, str), "the server answered a request with an invalid request_id"
    assert answer.startswith("invalid request: 'request_id' must be an int or a string of <= 64 characters"), answer
    assert code == 1007 and server.alive()
    obs = make_observation(rng)
    with _client(server) as client:
        for good in (7, "r" * 64):
            reply = client.infer({**obs, "request_id": good})
            assert reply["request_id"] == good
            np.testing.assert_allclose(reply["actions"], _expected(runner, obs), rtol=1e-5, atol=1e-6)


def test_tracebacks_off_sends_the_error_line_only(runner):
    """``send_tracebacks=False`` (``pointact serve --tracebacks off``): an internal error's frame names
    the error, not the server's files; the connection closes 1011 and the server serves on."""
    rng = np.random.default_rng(17)
    with _server("--tracebacks", "off") as srv:
        answer, code = _send_raw(srv, make_observation(rng, instruction="fail please"))
        assert answer == "RuntimeError: tiny policy failed on purpose", answer
        assert code == 1011
        assert "Traceback" in srv.log()  # the server's own log keeps it
        obs = make_observation(rng)
        with _client(srv) as client:
            np.testing.assert_allclose(client.infer(obs)["actions"], _expected(runner, obs), rtol=1e-5, atol=1e-6)


def test_control_frames(server):
    with _client(server) as client:
        assert client.infer({"__ctrl__": "episode_start", "__task__": "x"}) == {"__ack__": "ignored"}
        client.reset()
        with pytest.raises(ServerError, match="'__ctrl__' must be a string"):
            client.infer({"__ctrl__": np.zeros(3)})


def test_four_concurrent_clients_fifty_requests_each(server, runner):
    n_clients, n_requests = 4, 50
    rng = np.random.default_rng(2)
    observations = [[make_observation(rng, use_points=(i + j) % 2 == 0) for j in range(n_requests)] for i in range(n_clients)]
    expected = [[_expected(runner, o) for o in obs_list] for obs_list in observations]
    results: dict[int, list] = {}
    errors: list[BaseException] = []

    def work(i: int) -> None:
        try:
            with _client(server) as client:
                results[i] = [client.infer(o, timeout_s=30)["actions"] for o in observations[i]]
        except BaseException as err:
            errors.append(err)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(n_clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    assert sorted(results) == list(range(n_clients))
    for i in range(n_clients):
        assert len(results[i]) == n_requests
        for got, want in zip(results[i], expected[i]):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_client_disconnecting_mid_request_does_not_disturb_others(server, runner):
    rng = np.random.default_rng(3)
    slow = make_observation(rng, instruction="slow: this request takes 0.3 s")
    log_start = len(server.log())
    for _ in range(3):
        with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", proxy=None) as ws:
            unpackb(ws.recv(timeout=10))
            ws.send(packb(slow))
        # the socket is gone while the server is still computing its answer
    obs = make_observation(rng)
    with _client(server) as client:
        for _ in range(3):
            np.testing.assert_allclose(client.infer(obs)["actions"], _expected(runner, obs), rtol=1e-5, atol=1e-6)
    assert server.alive()
    new_log = server.log()[log_start:]
    assert "inference failed" not in new_log and new_log.count("disconnected") >= 3, new_log


def test_oversized_frame_is_refused_and_server_survives(server, runner):
    rng = np.random.default_rng(4)
    huge = make_observation(rng, use_points=True)
    huge["points"] = np.zeros((MAX_FRAME // 24 + 1000, 6), np.float32)  # > MAX_FRAME bytes on the wire
    with _client(server) as client, pytest.raises(ServerError, match="1009"):
        client.infer(huge)
    obs = make_observation(rng)
    with _client(server) as client:
        np.testing.assert_allclose(client.infer(obs)["actions"], _expected(runner, obs), rtol=1e-5, atol=1e-6)


BIG_FRAME = 24 * 1024 * 1024
IDLE_S = 1.5


@pytest.fixture(scope="module")
def bounded_server():
    """A server with frames up to 24 MiB, the default per-connection queue and a 1.5 s idle timeout."""
    with _server("--max-frame-bytes", str(BIG_FRAME), "--idle-timeout", str(IDLE_S)) as srv:
        yield srv


def test_pipelined_frames_are_not_buffered_without_bound(bounded_server, tmp_path):
    """While the model is busy, a connection buffers one further frame (``max_queued_frames=1``); then
    TCP backpressure holds the client, so six pipelined 16 MB frames cannot all sit in server memory."""
    rng = np.random.default_rng(13)
    gate = tmp_path / "open"
    frames = []
    for _ in range(6):
        obs = make_observation(rng, use_points=True, instruction=f"gate:{gate}")
        obs["points"] = rng.random((700_000, 6), dtype=np.float32)  # 16.8 MB, more than the socket buffers
        frames.append(packb(obs))
    sent: list[int] = []
    with websockets.sync.client.connect(f"ws://127.0.0.1:{bounded_server.port}", proxy=None, max_size=None) as ws:
        unpackb(ws.recv(timeout=10))

        def pipeline() -> None:
            for i, frame in enumerate(frames):
                ws.send(frame)
                sent.append(i)

        sender = threading.Thread(target=pipeline, daemon=True)
        sender.start()
        time.sleep(3.0)  # the model holds frame 0; the server reads at most one more
        accepted = len(sent)
        gate.touch()
        replies = [unpackb(ws.recv(timeout=60)) for _ in frames]
        sender.join(30)
    assert accepted <= 3, f"the server took {accepted} pipelined frames off the socket while its model was busy"
    assert all(r["actions"].shape == (H, A) for r in replies) and len(sent) == 6


def test_idle_connection_is_closed_active_one_is_not(bounded_server, runner):
    rng = np.random.default_rng(14)
    obs = make_observation(rng)
    with _client(bounded_server) as client:  # a request every 0.5 s keeps the connection open
        for _ in range(6):
            np.testing.assert_allclose(client.infer(obs)["actions"], _expected(runner, obs), rtol=1e-5, atol=1e-6)
            time.sleep(0.5)
    with websockets.sync.client.connect(f"ws://127.0.0.1:{bounded_server.port}", proxy=None) as ws:
        unpackb(ws.recv(timeout=10))
        start = time.monotonic()
        with pytest.raises(websockets.exceptions.ConnectionClosed) as info:
            ws.recv(timeout=20)
        waited = time.monotonic() - start
    assert info.value.rcvd is not None and info.value.rcvd.code == 1001, info.value
    assert "idle" in info.value.rcvd.reason
    assert IDLE_S - 0.2 < waited < 15, waited
    assert bounded_server.alive()


def test_healthz(server):
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("GET", "/healthz")
    resp = conn.getresponse()
    assert resp.status == 200 and resp.read() == b"OK\n"
    conn.close()


def test_api_key_refuses_without_and_serves_with(runner):
    with _server("--api-key", API_KEY, "--max-connections", "2") as srv:
        with pytest.raises(AuthenticationError, match="401"):
            _client(srv)
        with pytest.raises(AuthenticationError, match="401"):
            _client(srv, api_key="wrong-key-000000")
        obs = make_observation(np.random.default_rng(5))
        with _client(srv, api_key=API_KEY) as client:
            np.testing.assert_allclose(client.infer(obs)["actions"], _expected(runner, obs), rtol=1e-5, atol=1e-6)
            with _client(srv, api_key=API_KEY), pytest.raises(ServerError, match="HTTP 503"):
                _client(srv, api_key=API_KEY)  # a third client is over --max-connections 2
        conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
        conn.request("GET", "/healthz")  # health checks need no key
        assert conn.getresponse().status == 200
        conn.close()
        assert srv.stop(signal.SIGINT, timeout_s=15) == 0, srv.log()  # Ctrl-C is a clean stop too
        assert "server stopped after 1 requests" in srv.log()


def test_zz_clean_shutdown_on_sigterm_with_a_client_connected(server):
    """Runs last in this module: stops the shared server."""
    client = _client(server)
    client.infer(make_observation(np.random.default_rng(6)))
    assert server.stop(signal.SIGTERM, timeout_s=15) == 0, server.log()
    assert "server stopped after" in server.log()
    with pytest.raises(ServerError):
        client.infer(make_observation(np.random.default_rng(7)))
    client.close()
