"""A closed-loop rollout against a policy server, for any gymnasium-style simulator.

The environment needs ``reset(seed=...) -> (obs, info)`` and ``step(action) -> (obs, reward,
terminated, truncated, info)``, with ``obs`` the raw observation of ``pointact.serve.schema``
(``pointact.envs.metaworld.MetaWorldEnv`` is one). Example, simulator and server in two
processes (or machines)::

    # terminal 1 (the policy's environment)
    pointact serve runs/metaworld-reach/checkpoint --port 8000

    # terminal 2 (the simulator's environment)
    from pointact_client import WebsocketClientPolicy
    from pointact_client.runtime import run_episode
    from pointact.envs.metaworld import MetaWorldEnv

    policy = WebsocketClientPolicy("127.0.0.1", 8000)
    env = MetaWorldEnv(task="reach")
    result = run_episode(policy, env, seed=0, max_steps=200,
                         replan_every=policy.get_server_metadata()["n_action_steps"])
    print(result["success"], result["steps"], result["requests"])
"""

from __future__ import annotations

import logging
import time
from typing import Any, Protocol

import numpy as np

from pointact_client.action_chunk_broker import ActionChunkBroker
from pointact_client.async_runtime import AsyncChunkBroker, AsyncConfig

logger = logging.getLogger(__name__)


class _Env(Protocol):
    def reset(self, seed: int | None = None) -> tuple[dict, dict]: ...

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]: ...


class _ChunkPolicy(Protocol):
    def infer(self, obs: dict) -> dict: ...


def run_episode(
    policy: _ChunkPolicy,
    env: _Env,
    *,
    replan_every: int,
    max_steps: int,
    seed: int | None = None,
    async_config: AsyncConfig | None = None,
    control_period_s: float | None = None,
) -> dict[str, Any]:
    """Roll out one episode, at most ``max_steps`` steps.

    Synchronous by default (a new chunk every ``replan_every`` steps, the loop waits for it);
    with ``async_config`` the next chunk is requested while the current one executes
    (:class:`~pointact_client.async_runtime.AsyncChunkBroker`; ``replan_every`` is then unused).
    ``control_period_s`` runs the loop at a fixed rate like a robot's controller (each step
    lasts at least that long: waiting for the server adds to it, overlapped inference does not).

    Returns ``{"success": bool (info["success"] at any step), "steps": int, "return": float,
    "requests": int (server round trips), "request_ms": list[float] (client-side latency of each
    synchronous request, or of each blocking wait when asynchronous), "wall_s": float, "wait_s": float
    (time the loop was blocked on the server), "actions": float32 (steps, A), "states": float32
    (steps + 1, S) the observed ``obs["state"]`` (absent when the env has none), "stats": dict
    (asynchronous broker counters)}``.
    """
    if not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    if control_period_s is not None and not control_period_s > 0:
        raise ValueError(f"control_period_s must be > 0 seconds or None, got {control_period_s!r}")
    broker: Any
    if async_config is not None:
        broker = AsyncChunkBroker(policy, async_config)
        broker.reset()
    else:
        if hasattr(policy, "reset"):
            policy.reset()
        broker = ActionChunkBroker(policy, replan_every)
    obs, _ = env.reset(seed=seed)
    success, total_reward, actions, request_ms, states = False, 0.0, [], [], []
    steps, wait_s = 0, 0.0
    t_start = time.perf_counter()
    try:
        for steps in range(1, max_steps + 1):  # noqa: B007 - steps is reported after the loop
            t_step = time.perf_counter()
            if "state" in obs:
                states.append(np.asarray(obs["state"], dtype=np.float32))
            out = broker.infer(obs)
            if async_config is not None:
                waited = out["waited_s"]
                if waited > 0:
                    request_ms.append(waited * 1e3)
            else:
                waited = time.perf_counter() - t_step if out["replanned"] else 0.0
                if out["replanned"]:
                    request_ms.append(waited * 1e3)
            wait_s += waited
            action = np.asarray(out["actions"], dtype=np.float32)
            actions.append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            total_reward += float(reward)
            success = success or bool(info.get("success", False))
            if terminated or truncated:
                break
            if control_period_s is not None:
                time.sleep(max(control_period_s - (time.perf_counter() - t_step), 0.0))
    finally:
        stats = dict(getattr(broker, "stats", {}))
        if async_config is not None:
            broker.close()
    if "state" in obs:
        states.append(np.asarray(obs["state"], dtype=np.float32))
    requests = int(stats["requests"]) if async_config is not None else len(request_ms)
    logger.info("episode done: success=%s steps=%d requests=%d wait %.2f s", success, steps, requests, wait_s)
    out = {
        "success": success, "steps": steps, "return": total_reward, "requests": requests,
        "request_ms": request_ms, "wall_s": time.perf_counter() - t_start, "wait_s": wait_s,
        "actions": np.stack(actions), "stats": stats,
    }  # fmt: skip
    if states:
        out["states"] = np.stack(states)
    return out


class DelayedPolicy:
    """A policy whose ``infer`` first sleeps ``delay_s`` seconds: an artificial round-trip latency, to
    measure how a rollout (synchronous or :class:`~pointact_client.async_runtime.AsyncChunkBroker`)
    behaves behind a slow network or server. ``reset`` passes through."""

    def __init__(self, policy: Any, delay_s: float):
        self.policy, self.delay_s = policy, delay_s

    def infer(self, obs: dict) -> dict:
        time.sleep(self.delay_s)
        return self.policy.infer(obs)

    def reset(self) -> None:
        self.policy.reset()


def mean_squared_jerk(positions: np.ndarray) -> float:
    """Mean squared jerk of a trajectory ``(T, D)`` sampled once per control step: ``mean ||Δ³x||²``
    in the positions' units per step³, squared (0 for fewer than 4 samples)."""
    x = np.asarray(positions, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"positions must be (T, D), got shape {x.shape}")
    if x.shape[0] < 4:
        return 0.0
    return float((np.diff(x, n=3, axis=0) ** 2).sum(1).mean())
