"""Wire encoding, observation schema and action-chunk broker (no server process)."""

from __future__ import annotations

import subprocess
import sys

import msgpack
import numpy as np
import pytest

from pointact.client import ActionChunkBroker, DecodeError, DecodeLimits, packb, unpackb
from pointact.serve import ObservationError, ObservationSpec, ServeLimits, validate_observation
from tests.serve.tiny_policy import CAMERA, S, make_observation

ROUND_TRIP = [
    1,
    1.0,
    "hello",
    np.bool_(True),
    np.array([1, 2, 3])[0],
    np.str_("asdf"),
    [1, 2, 3],
    {"key": [1, 2, 3]},
    np.array(1.0),
    np.array([1, 2, 3], dtype=np.int32),
    np.array(["asdf", "qwer"]),
    np.array([True, False]),
    np.array([[1.0, 2.0], [3.0, 4.0]], dtype=np.float32),
    np.arange(8, dtype=np.int16).reshape(2, 2, 2),
    np.array([np.nan, np.inf, -np.inf]),
    np.zeros((0, 6), dtype=np.float32),
    np.arange(12, dtype=">f4").reshape(3, 4),
    np.arange(24, dtype=np.float64).reshape(4, 6)[:, ::2],  # non-contiguous view
    {"arr": np.array([1, 2, 3]), "nested": {"arr": np.array([4, 5, 6], dtype=np.uint8)}},
]


def _assert_same(expected, actual):
    if isinstance(expected, dict):
        assert isinstance(actual, dict) and expected.keys() == actual.keys()
        for k in expected:
            _assert_same(expected[k], actual[k])
    elif isinstance(expected, list):
        assert isinstance(actual, list) and len(expected) == len(actual)
        for e, a in zip(expected, actual):
            _assert_same(e, a)
    elif isinstance(expected, np.ndarray):
        assert isinstance(actual, np.ndarray)
        assert actual.dtype == expected.dtype and actual.shape == expected.shape
        np.testing.assert_array_equal(actual, expected)
    else:
        # numpy scalars keep their type; np.str_ travels as a msgpack str (it is one), as in openpi
        if isinstance(expected, np.generic) and not isinstance(expected, str):
            assert type(actual) is type(expected)
        assert actual == expected


@pytest.mark.parametrize("value", ROUND_TRIP, ids=lambda v: type(v).__name__)
def test_round_trip(value):
    _assert_same(value, unpackb(packb(value)))


def test_encoding_is_the_openpi_layout():
    """The bytes on the wire are the openpi maps, readable by plain msgpack (byte keys, raw data)."""
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    raw = msgpack.unpackb(packb({"a": arr, "s": np.int64(7)}), raw=False)
    assert raw["a"] == {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    assert raw["s"] == {b"__npgeneric__": True, b"data": 7, b"dtype": "<i8"}
    # ... and a frame built by hand in that layout decodes to the array.
    hand = msgpack.packb({b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": "<f4", b"shape": (2, 3)}, use_bin_type=True)
    np.testing.assert_array_equal(unpackb(hand), arr)


@pytest.mark.parametrize(
    "value", [np.array([object(), 1], dtype=object), np.zeros(2, dtype=[("a", "f4")]), np.ones(2, dtype=np.complex64)]
)
def test_object_structured_and_complex_arrays_are_refused(value):
    with pytest.raises(ValueError, match="cannot be sent"):
        packb(value)


def _header(dtype="<f4", shape=(2,), data=b"\0" * 8):
    return msgpack.packb({b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}, use_bin_type=True)


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        (_header(dtype="|O"), "cannot be sent"),
        (_header(dtype="|V8"), "cannot be sent"),
        (_header(dtype="not-a-dtype"), "not a numpy dtype"),
        (_header(shape=(3,)), "needs 12 data bytes, got 8"),
        (_header(shape=(-1,)), "non-negative"),
        (_header(shape=(1 << 20, 1 << 20)), "elements, the limit"),
        (_header(shape=(1,) * 9, data=b"\0" * 4), "dimensions"),
        (msgpack.packb({b"__npgeneric__": True, b"data": [1], b"dtype": "<f4"}, use_bin_type=True), "scalar data"),
        (b"\xc1\x00", "not valid msgpack"),
    ],
)
def test_hostile_headers_are_refused_before_allocation(frame, message):
    with pytest.raises(DecodeError, match=message):
        unpackb(frame, DecodeLimits(max_elements=1 << 24))


def test_decoded_arrays_are_read_only_views_and_pickle_is_never_used():
    out = unpackb(packb(np.ones(4, dtype=np.float32)))
    assert not out.flags.writeable
    # A msgpack ext type (how pickle-based encoders smuggle objects) is not decoded into an object.
    ext = msgpack.packb(msgpack.ExtType(42, b"cos\nsystem\n"))
    assert isinstance(unpackb(ext), msgpack.ExtType)


SPEC = ObservationSpec(image_cameras=(CAMERA,), state_dim=S)


def test_valid_observation_is_cleaned_to_the_contract():
    rng = np.random.default_rng(0)
    obs = make_observation(rng)
    obs["state"] = obs["state"].astype(np.float64)
    obs["extra"] = "ignored"
    obs["images"]["unused_cam"] = np.zeros((2, 2, 3), np.uint8)
    clean = validate_observation(unpackb(packb(obs)), SPEC)
    assert set(clean) == {"images", "depths", "K_cam", "T_world_cam", "state", "instruction"}
    assert set(clean["images"]) == {CAMERA}
    assert clean["state"].dtype == np.float32 and clean["state"].flags.writeable
    np.testing.assert_array_equal(clean["depths"][CAMERA], obs["depths"][CAMERA])
    pts = make_observation(rng, use_points=True)
    pts["prompt"] = pts.pop("instruction")
    clean = validate_observation(pts, SPEC)
    assert "points" in clean and "depths" not in clean and clean["instruction"] == "push the cube"


def _broken(mutate):
    obs = make_observation(np.random.default_rng(1))
    mutate(obs)
    return obs


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda o: o.pop("state"), "missing key 'state'"),
        (lambda o: o.pop("depths"), "missing key 'depths'"),
        (lambda o: o.pop("instruction"), "missing key 'instruction'"),
        (lambda o: o["images"].pop(CAMERA), r"obs\['images'\] is missing cameras \['front'\]"),
        (lambda o: o["images"].__setitem__(CAMERA, o["images"][CAMERA].astype(np.float32)), "must be uint8"),
        (lambda o: o.__setitem__("state", np.zeros(S + 1, np.float32)), r"shape \(5,\), got \(6,\)"),
        (lambda o: o.__setitem__("state", np.arange(S)), "must be a float array"),
        (lambda o: o.__setitem__("state", [0.0] * S), "must be a numpy array"),
        (lambda o: o["state"].__setitem__(0, np.nan), "NaN or inf"),
        (lambda o: o["K_cam"].__setitem__(CAMERA, np.eye(4, dtype=np.float32)), r"K_cam'\]\['front'\] must have shape \(3, 3\)"),
        (lambda o: o["T_world_cam"][CAMERA].__setitem__((3, 0), 1.0), "rigid"),
        (lambda o: o["depths"].__setitem__(CAMERA, np.ones((8, 8), np.float32)), "must be aligned"),
        (lambda o: o.__setitem__("points", np.ones((4, 3), np.float32)), r"points'\] must have shape \(N, 6\)"),
        (lambda o: o.__setitem__("points", np.ones((2_000, 6), np.float32)), "limit is 1000"),
        (lambda o: o.__setitem__("instruction", "x" * 5000), "characters"),
        (lambda o: o.__setitem__("instruction", 3), "must be a string"),
    ],
)
def test_invalid_observation_names_the_problem(mutate, message):
    with pytest.raises(ObservationError, match=message):
        validate_observation(_broken(mutate), SPEC, ServeLimits(max_points=1000))


def test_spec_and_limits_validate():
    with pytest.raises(ValueError, match="state_dim"):
        ObservationSpec(image_cameras=("a",), state_dim=-1)
    with pytest.raises(ValueError, match="point_source"):
        ObservationSpec(image_cameras=("a",), state_dim=1, point_source="lidar")
    with pytest.raises(ValueError, match="max_frame_bytes"):
        ServeLimits(max_frame_bytes=10)


class _CountingChunkPolicy:
    """Returns chunk rows ``[[c, 0], [c, 1], ...]`` where c counts the calls."""

    def __init__(self, horizon: int):
        self.calls, self.horizon = 0, horizon

    def infer(self, obs: dict) -> dict:
        self.calls += 1
        steps = np.arange(self.horizon, dtype=np.float32)
        return {"actions": np.stack([np.full(self.horizon, self.calls, np.float32), steps], 1), "server_timing": {"infer_ms": 1.0}}


def test_broker_replans_every_k_steps():
    policy = _CountingChunkPolicy(horizon=5)
    broker = ActionChunkBroker(policy, replan_every=3)
    outs = [broker.infer({}) for _ in range(7)]
    assert policy.calls == 3
    assert [tuple(o["actions"]) for o in outs] == [(1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2), (3, 0)]
    assert [o["replanned"] for o in outs] == [True, False, False, True, False, False, True]
    broker.reset()
    assert tuple(broker.infer({})["actions"]) == (4, 0)
    with pytest.raises(ValueError, match="exceeds the chunk length H=5"):
        ActionChunkBroker(_CountingChunkPolicy(horizon=5), replan_every=6).infer({})
    with pytest.raises(ValueError, match="replan_every"):
        ActionChunkBroker(policy, replan_every=0)


def test_client_imports_no_torch_and_no_other_pointact_module():
    code = (
        "import sys, pointact.client, pointact.client.websocket_client_policy;"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.') or "
        "(m.startswith('pointact.') and not m.startswith('pointact.client')));"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr


def test_server_config_and_runner_info_validate():
    from pointact.serve import RunnerInfo, ServerConfig

    assert ServerConfig().host == "127.0.0.1"  # safe by default: this machine only
    with pytest.raises(ValueError, match="at least 8 characters"):
        ServerConfig(api_key="short")
    with pytest.raises(ValueError, match="port"):
        ServerConfig(port=70000)
    with pytest.raises(ValueError, match="n_action_steps"):
        RunnerInfo("x", action_dim=2, chunk_size=4, n_action_steps=5)


def test_loading_refuses_a_directory_that_is_no_checkpoint(tmp_path):
    from pointact.data.inference import InferencePolicy

    with pytest.raises(ValueError, match="not a checkpoint directory"):
        InferencePolicy.from_checkpoint(tmp_path)


def test_client_gives_up_when_no_server_listens():
    import socket

    from pointact.client import WebsocketClientPolicy

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(TimeoutError, match="pointact serve"):
        WebsocketClientPolicy("127.0.0.1", port, wait_timeout_s=0.3)
