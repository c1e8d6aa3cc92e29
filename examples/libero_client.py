"""Drive a LIBERO task with a policy served by ``pointact serve`` (two processes), from the standard init states.

The simulator side needs only ``pointact.client`` (numpy, msgpack, websockets) and the LIBERO adapter;
the policy may run on another machine::

    pointact serve outputs/demo_libero_object/train/checkpoints/last --port 8000     # terminal 1
    python examples/libero_client.py --suite object --task 0 --episodes 3 --port 8000  # terminal 2

Each episode starts from one of the task's fixed evaluation init states (``--init-state`` is the
first), runs the protocol's no-op wait steps inside ``reset``, and asks the server for a new chunk
every ``n_action_steps`` steps (the server's metadata says how many), up to the suite's step limit
(``--max-steps``). The cameras are rendered only at the steps where the client asks for a chunk, as
``pointact eval --env libero`` does: LIBERO steps several times faster without them.

``--compare RESULTS_JSON`` checks the served episodes against a ``pointact eval --env libero``
run of the same checkpoint (its ``results.json``): per init state, the same success and the same
episode length; the exit code is 1 if any differs. Start the server with ``--threads 1`` for it:
the evaluation runs one torch thread per simulator, and GEMMs on another thread count round
differently in the last bits, which a grasp in contact can turn into another episode.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Any

import numpy as np

from pointact.client import WebsocketClientPolicy
from pointact.client.runtime import run_episode
from pointact.envs.libero import LiberoEnv, LiberoEnvConfig

logger = logging.getLogger("libero_client")


class RenderWhenReplanning:
    """A :class:`LiberoEnv` whose ``step`` renders the cameras only every ``every``-th step.

    The client's chunk broker sends an observation to the server at the first step and then every
    ``every`` steps (when its queue of ``every`` actions is empty); the other steps' observations
    are never read, so they carry the state and the instruction only.
    """

    def __init__(self, env: LiberoEnv, every: int) -> None:
        if every < 1:
            raise ValueError(f"every must be >= 1 step, got {every}")
        self.env, self.every, self.t = env, every, 0

    def reset(self, seed: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        self.t = 0
        return self.env.reset(seed=seed)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        self.t += 1
        return self.env.step(action, render=self.t % self.every == 0)

    def close(self) -> None:
        self.env.close()


def served_cameras(meta: dict[str, Any]) -> tuple[tuple[str, ...], int | None]:
    """The cameras the server's observation schema asks for (VLM views and cloud depth views) and the
    image side the checkpoint was recorded at (``None`` if its processor does not say one)."""
    schema = meta["observation_schema"]
    cameras = tuple(dict.fromkeys([*schema["images"]["cameras"], *schema.get("depths", {}).get("cameras", [])]))
    sizes = {h for h, _ in (meta.get("processor", {}).get("camera_hw") or {}).values()}
    return cameras, (sizes.pop() if len(sizes) == 1 else None)


def run_served_episodes(client: WebsocketClientPolicy, suite: str, task_id: int, init_states: list[int],
                        max_steps: int | None = None, image_size: int | None = None) -> list[dict[str, Any]]:
    """One served episode per init state of ``suite`` task ``task_id``: ``[{"init_state_id", "success", "steps"}]``.

    ``max_steps``: policy steps per episode (``None`` = the suite's protocol limit); ``image_size``:
    rendered side (``None`` = the checkpoint's recorded size).
    """
    meta = client.get_server_metadata()
    cameras, recorded = served_cameras(meta)
    size = image_size or recorded or 256
    env = LiberoEnv(LiberoEnvConfig(suite=suite, task_id=task_id, cameras=cameras, image_size=size,
                                    max_episode_steps=max_steps))
    every = int(meta["n_action_steps"])
    out = []
    try:
        lazy = RenderWhenReplanning(env, every)
        for init_state in init_states:
            result = run_episode(client, lazy, seed=init_state, max_steps=env.cfg.episode_steps, replan_every=every)
            out.append({"task_id": task_id, "init_state_id": int(init_state), "success": bool(result["success"]),
                        "steps": int(result["steps"]), "requests": int(result["requests"])})
            logger.info("task %d init state %d: success=%s steps=%d", task_id, init_state, result["success"],
                        result["steps"])
    finally:
        env.close()
    return out


def compare_with_eval(served: list[dict[str, Any]], results: dict[str, Any]) -> list[dict[str, Any]]:
    """Rows ``{task_id, init_state_id, eval_success, eval_steps, served_success, served_steps, same}`` for every
    served episode, matched with the evaluation's per-episode record (``results["episodes"]``)."""
    by_key = {(int(e["task_id"]), int(e["init_state_id"])): (bool(e["success"]), int(e["steps"]))
              for e in results["episodes"]}
    rows = []
    for s in served:
        key = (s["task_id"], s["init_state_id"])
        if key not in by_key:
            raise ValueError(f"task {key[0]} init state {key[1]} is not in the evaluation results; evaluate it first")
        ok, steps = by_key[key]
        rows.append({"task_id": key[0], "init_state_id": key[1], "eval_success": ok, "eval_steps": steps,
                     "served_success": s["success"], "served_steps": s["steps"],
                     "same": ok == s["success"] and steps == s["steps"]})
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="spatial", help="spatial | object | goal | 10")
    parser.add_argument("--task", type=int, default=0, help="task index within the suite")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--episodes", type=int, default=3, help="init states to run")
    parser.add_argument("--init-state", type=int, default=0, help="first standard init state (0-49)")
    parser.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the suite's)")
    parser.add_argument("--image-size", type=int, default=None,
                        help="rendered image side (default: the checkpoint's recorded size from its processor)")
    parser.add_argument("--compare", default=None, metavar="RESULTS_JSON",
                        help="a pointact eval --env libero results.json of the same checkpoint to compare with")
    parser.add_argument("--out", default=None, help="write the served episodes (and the comparison) as JSON here")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.init_state < 0 or args.episodes < 1 or args.init_state + args.episodes > 50:
        parser.error(f"--init-state {args.init_state} + --episodes {args.episodes} must stay within the 50 init states")

    with WebsocketClientPolicy(args.host, args.port, api_key=args.api_key, wait_timeout_s=60) as client:
        served = run_served_episodes(client, args.suite, args.task,
                                     list(range(args.init_state, args.init_state + args.episodes)),
                                     max_steps=args.max_steps, image_size=args.image_size)
    report: dict[str, Any] = {"served": served}
    code = 0
    if args.compare:
        with open(args.compare) as f:
            rows = compare_with_eval(served, json.load(f))
        report["compare"] = rows
        same = sum(r["same"] for r in rows)
        for r in rows:
            logger.info("task %d init state %d: eval %s/%d served %s/%d %s", r["task_id"], r["init_state_id"],
                        r["eval_success"], r["eval_steps"], r["served_success"], r["served_steps"],
                        "same" if r["same"] else "DIFFERENT")
        logger.info("identical outcome and length on %d/%d init states", same, len(rows))
        code = 0 if same == len(rows) else 1
    logger.info("success %d/%d", sum(s["success"] for s in served), len(served))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    return code


if __name__ == "__main__":
    sys.exit(main())
