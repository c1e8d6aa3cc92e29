"""``DelayedPolicy``: the latency wrapper the async-serving benchmark and the SO-101 example put in front
of a served policy."""

import time

from pointact.client.runtime import DelayedPolicy


class _Recorder:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def infer(self, obs: dict) -> dict:
        self.calls.append("infer")
        return {"actions": obs["x"] * 2}

    def reset(self) -> None:
        self.calls.append("reset")


def test_infer_waits_the_delay_then_answers_as_the_policy_and_reset_passes_through():
    inner = _Recorder()
    policy = DelayedPolicy(inner, delay_s=0.05)
    t = time.perf_counter()
    reply = policy.infer({"x": 3})
    assert time.perf_counter() - t >= 0.05
    assert reply == {"actions": 6}
    policy.reset()
    assert inner.calls == ["infer", "reset"]
