"""pointact-client on its own: the wire encoding and the chunk broker (numpy, msgpack only)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from pointact_client import ActionChunkBroker, DecodeError, DecodeLimits, packb, unpackb


def test_arrays_round_trip_bit_exact_and_read_only():
    x = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.int64(7), "s": "text", "n": [1, 2.5, None]}
    y = unpackb(packb(x))
    np.testing.assert_array_equal(y["a"], x["a"])
    assert y["a"].dtype == np.float32 and not y["a"].flags.writeable
    assert y["b"] == 7 and isinstance(y["b"], np.int64) and y["s"] == "text" and y["n"] == [1, 2.5, None]


def test_object_arrays_and_lying_headers_are_refused():
    with pytest.raises(ValueError, match="cannot be sent"):
        packb(np.array([object()]))
    lying = {b"__ndarray__": True, b"data": bytes(16), b"dtype": "<f4", b"shape": [5]}  # 16 bytes, 5 floats
    with pytest.raises(DecodeError, match="needs 20 data bytes, got 16"):
        unpackb(msgpack.packb(lying, use_bin_type=True))
    with pytest.raises(DecodeError, match="limit"):
        unpackb(packb(np.zeros((10, 10), np.uint8)), DecodeLimits(max_elements=50))


class _Counter:
    """A chunk policy: chunk k is [[k, 0], [k, 1], ...] (H rows)."""

    def __init__(self, horizon: int = 4):
        self.calls, self.horizon = 0, horizon

    def infer(self, obs: dict) -> dict:
        chunk = np.stack([np.full(self.horizon, self.calls), np.arange(self.horizon)], 1).astype(np.float32)
        self.calls += 1
        return {"actions": chunk}


def test_broker_replans_every_k_steps():
    policy = _Counter()
    broker = ActionChunkBroker(policy, replan_every=2)
    rows = [tuple(broker.infer({})["actions"]) for _ in range(5)]
    assert rows == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)] and policy.calls == 3
    with pytest.raises(ValueError, match="exceeds the chunk length"):
        ActionChunkBroker(_Counter(horizon=2), replan_every=3).infer({})
