"""Synchronous vs asynchronous chunk execution on Meta-World through a real ``pointact serve``.

One server process serves CHECKPOINT; the simulator runs here at a fixed control rate (a robot's
controller), and every request is delayed by ``--delay-ms`` on the client side (an artificial
network / slower-policy latency, slept in the thread that owns the connection). Modes, on the
same seeds:

- ``sync``: the loop stops for every round trip, a new chunk every ``n_action_steps`` steps
  (``ActionChunkBroker``);
- ``async-switch`` / ``async-blend``: the next chunk is requested at row ``--request-at`` of the
  current one while it keeps executing (``AsyncChunkBroker``), taken up latency-compensated,
  either switched to or blended over the overlap (``--blend-weights``).

Per mode: success rate, wall time per episode (and per step), mean squared jerk of the hand
trajectory (third difference of the observed hand xyz, mm per step³, squared), time blocked on
the server, requests and discarded replies. JSON to ``--out``; a Markdown table on stdout.

    .venv/bin/python benchmarks/async_serving.py outputs/demo/train/checkpoints/last \\
        --tasks drawer-close,button-press-topdown --episodes 5 --delay-ms 100 --control-hz 10
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np

from pointact.client import AsyncConfig, WebsocketClientPolicy
from pointact.client.runtime import DelayedPolicy, mean_squared_jerk, run_episode
from pointact.envs.metaworld import EVAL_SEED_BASE, MetaWorldEnv, MetaWorldEnvConfig
from pointact.serve.process import ServerProcess, python_module_argv

log = logging.getLogger("async_serving")


def run_mode(policy, meta, mode: str, args, env: MetaWorldEnv, task: str, seeds: list[int]) -> list[dict]:
    async_cfg = None
    if mode != "sync":
        async_cfg = AsyncConfig(request_at=args.request_at, overlap=mode.split("-")[1],
                                blend_weights=tuple(args.blend_weights), max_staleness=args.max_staleness)
    rows = []
    for seed in seeds:
        res = run_episode(policy, env, seed=seed, max_steps=args.max_steps, replan_every=int(meta["n_action_steps"]),
                          async_config=async_cfg, control_period_s=1.0 / args.control_hz)
        hand_mm = res["states"][:, :3] * 1e3
        rows.append({
            "task": task, "seed": seed, "mode": mode, "success": bool(res["success"]), "steps": res["steps"],
            "wall_s": res["wall_s"], "wait_s": res["wait_s"], "requests": res["requests"],
            "jerk_mm2": mean_squared_jerk(hand_mm), "action_jerk": mean_squared_jerk(res["actions"][:, :3]),
            "discarded": int(res["stats"].get("discarded_stale", 0) + res["stats"].get("discarded_mismatched", 0)),
            "holds": int(res["stats"].get("holds", 0)),
        })
        log.info("%s %s seed %d: success=%s steps=%d wall %.1f s wait %.1f s jerk %.4f", mode, task, seed,
                 res["success"], res["steps"], res["wall_s"], res["wait_s"], rows[-1]["jerk_mm2"])
    return rows


def summarise(rows: list[dict], modes: list[str]) -> list[dict]:
    out = []
    for mode in modes:
        r = [x for x in rows if x["mode"] == mode]
        steps = sum(x["steps"] for x in r)
        out.append({
            "mode": mode, "episodes": len(r), "success": float(np.mean([x["success"] for x in r])),
            "wall_s_per_episode": float(np.mean([x["wall_s"] for x in r])),
            "ms_per_step": 1e3 * sum(x["wall_s"] for x in r) / steps,
            "steps_per_episode": steps / len(r),
            "wait_s_per_episode": float(np.mean([x["wait_s"] for x in r])),
            "jerk_mm2": float(np.mean([x["jerk_mm2"] for x in r])),
            "action_jerk": float(np.mean([x["action_jerk"] for x in r])),
            "requests_per_episode": float(np.mean([x["requests"] for x in r])),
            "discarded": sum(x["discarded"] for x in r), "holds": sum(x["holds"] for x in r),
        })
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a policy checkpoint directory (pointact train output)")
    parser.add_argument("--tasks", default="drawer-close,button-press-topdown")
    parser.add_argument("--episodes", type=int, default=5, help="episodes per task and mode (same seeds)")
    parser.add_argument("--seed", type=int, default=EVAL_SEED_BASE, help="first seed (evaluation range)")
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--delay-ms", type=float, default=100.0, help="artificial latency added to every request")
    parser.add_argument("--control-hz", type=float, default=10.0, help="control rate of the simulated robot")
    parser.add_argument("--request-at", type=int, default=2, help="async: chunk row at which the next chunk is requested")
    parser.add_argument("--max-staleness", type=int, default=None, help="async: last chunk row ever executed")
    parser.add_argument("--blend-weights", type=float, nargs="+", default=[0.25, 0.5, 0.75])
    parser.add_argument("--modes", default="sync,async-switch,async-blend")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the server")
    parser.add_argument("--out", default="async_serving.json")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    modes = args.modes.split(",")
    tasks = args.tasks.split(",")

    argv = python_module_argv("pointact.cli.main", "serve", args.checkpoint, "--port", "0", "--threads",
                              str(args.threads))
    rows: list[dict] = []
    t0 = time.perf_counter()
    with ServerProcess(argv, ready_timeout_s=300) as srv:
        client = WebsocketClientPolicy("127.0.0.1", srv.port, wait_timeout_s=300)
        meta = client.get_server_metadata()
        policy = DelayedPolicy(client, args.delay_ms / 1e3)
        schema = meta["observation_schema"]
        cameras = tuple(dict.fromkeys([*schema["images"]["cameras"], *schema.get("depths", {}).get("cameras", [])]))
        for task in tasks:
            env = MetaWorldEnv(MetaWorldEnvConfig(task=task, cameras=cameras))
            seeds = [args.seed + i for i in range(args.episodes)]
            try:
                for mode in modes:  # interleaved per task, so machine-load drift hits every mode alike
                    rows.extend(run_mode(policy, meta, mode, args, env, task, seeds))
            finally:
                env.close()
        client.close()
    summary = summarise(rows, modes)
    result = {
        "checkpoint": str(Path(args.checkpoint).resolve()), "args": vars(args), "chunk_size": meta["chunk_size"],
        "n_action_steps": meta["n_action_steps"], "summary": summary, "episodes": rows,
        "machine": {"platform": platform.platform(), "python": sys.version.split()[0]},
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()), "total_s": time.perf_counter() - t0,
    }  # fmt: skip
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"\n{len(tasks)} tasks x {args.episodes} episodes per mode, delay {args.delay_ms:.0f} ms, "
          f"{args.control_hz:g} Hz control, H = {meta['chunk_size']}, sync replans every {meta['n_action_steps']}, "
          f"async requests at row {args.request_at}\n")
    print("| mode | success | wall s / episode | ms / step | steps / episode | blocked s / episode | "
          "hand jerk (mm/step³)² | action jerk | requests / episode | discarded |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for s in summary:
        print(f"| {s['mode']} | {100 * s['success']:.0f}% | {s['wall_s_per_episode']:.1f} | {s['ms_per_step']:.0f} | "
              f"{s['steps_per_episode']:.0f} | {s['wait_s_per_episode']:.2f} | {s['jerk_mm2']:.3f} | "
              f"{s['action_jerk']:.4f} | {s['requests_per_episode']:.1f} | {s['discarded']} |")


if __name__ == "__main__":
    main()
