"""Drive a Meta-World task with a policy served by ``pointact serve`` (two processes).

The simulator side needs only ``pointact.client`` (numpy, msgpack, websockets) and the env;
the policy may run on another machine::

    pointact serve outputs/demo/train/checkpoints/last --port 8000      # terminal 1
    python examples/metaworld_client.py --task door-open --port 8000     # terminal 2

``examples/served_vs_eval.py`` runs both sides itself and compares the served rollouts with
``pointact eval`` seed by seed.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from pointact.client import WebsocketClientPolicy
from pointact.client.runtime import run_episode
from pointact.envs.metaworld import MetaWorldEnv, MetaWorldEnvConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="door-open", help="any Meta-World v3 task name")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1_000_000, help="first seed (demo training seeds are below 1e6)")
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--image-size", type=int, default=None,
                        help="rendered image side (default: the checkpoint's recorded size from its processor)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    policy = WebsocketClientPolicy(args.host, args.port, api_key=args.api_key)
    meta = policy.get_server_metadata()
    schema = meta["observation_schema"]
    # Render every camera the server asks for (VLM image views and depth views for the cloud) at the
    # size the checkpoint was recorded at (its processor says both).
    cameras = tuple(dict.fromkeys([*schema["images"]["cameras"], *schema.get("depths", {}).get("cameras", [])]))
    sizes = {h for h, _ in (meta.get("processor", {}).get("camera_hw") or {}).values()}
    image_size = args.image_size or (sizes.pop() if len(sizes) == 1 else 128)
    env = MetaWorldEnv(MetaWorldEnvConfig(task=args.task, cameras=cameras, image_size=image_size,
                                          max_episode_steps=args.max_steps))
    successes, latencies = [], []
    for episode in range(args.episodes):
        result = run_episode(policy, env, seed=args.seed + episode, max_steps=args.max_steps,
                             replan_every=int(meta["n_action_steps"]))
        successes.append(result["success"])
        latencies.extend(result["request_ms"])
        logging.info("episode %d: success=%s steps=%d", episode, result["success"], result["steps"])
    env.close()
    logging.info("success %d/%d, request latency p50 %.1f ms", sum(successes), len(successes),
                 float(np.median(latencies)) if latencies else float("nan"))


if __name__ == "__main__":
    main()
