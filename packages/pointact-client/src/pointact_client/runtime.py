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

logger = logging.getLogger(__name__)


class _Env(Protocol):
    def reset(self, seed: int | None = None) -> tuple[dict, dict]: ...

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]: ...


class _ChunkPolicy(Protocol):
    def infer(self, obs: dict) -> dict: ...


def run_episode(
    policy: _ChunkPolicy, env: _Env, *, replan_every: int, max_steps: int, seed: int | None = None
) -> dict[str, Any]:
    """Roll out one episode: a new chunk every ``replan_every`` steps, at most ``max_steps`` steps.

    Returns ``{"success": bool (info["success"] at any step), "steps": int, "return": float,
    "requests": int (server round trips), "request_ms": list[float] (client-side latency of each),
    "actions": float32 (steps, A)}``.
    """
    if not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    if hasattr(policy, "reset"):
        policy.reset()
    broker = ActionChunkBroker(policy, replan_every)
    obs, _ = env.reset(seed=seed)
    success, total_reward, actions, request_ms = False, 0.0, [], []
    steps = 0
    for steps in range(1, max_steps + 1):  # noqa: B007 - steps is reported after the loop
        start = time.perf_counter()
        out = broker.infer(obs)
        if out["replanned"]:
            request_ms.append((time.perf_counter() - start) * 1e3)
        action = np.asarray(out["actions"], dtype=np.float32)
        actions.append(action)
        obs, reward, terminated, truncated, info = env.step(action)
        total_reward += float(reward)
        success = success or bool(info.get("success", False))
        if terminated or truncated:
            break
    logger.info("episode done: success=%s steps=%d requests=%d", success, steps, len(request_ms))
    return {
        "success": success, "steps": steps, "return": total_reward, "requests": len(request_ms),
        "request_ms": request_ms, "actions": np.stack(actions),
    }
