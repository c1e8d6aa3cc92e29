"""Served vs evaluated: the same checkpoint through ``pointact serve`` + ``pointact.client`` and through
``pointact eval``, on the same Meta-World evaluation seeds; per-seed success and episode length compared.

1. ``pointact eval CKPT --env metaworld`` (a subprocess) writes ``results.json`` with the seeds,
   per-episode success and step counts;
2. ``pointact serve CKPT --port 0`` (a subprocess) serves the checkpoint;
3. for every evaluated seed a fresh ``MetaWorldEnv`` with the evaluation's env settings, rendering
   the cameras the server's schema names, is driven through ``WebsocketClientPolicy`` +
   ``run_episode`` (a new chunk every ``n_action_steps`` steps, the evaluation's step limit);
4. a per-seed table, and ``served_vs_eval.json``; the exit code is 1 if any seed differs.

On the demo checkpoint (about 10 minutes on 2 CPU cores for 5 seeds x 6 tasks)::

    python examples/served_vs_eval.py outputs/demo/train/checkpoints/last --episodes 5 --max-steps 250 \\
        --out outputs/served_vs_eval

``--batch-envs`` is passed to ``pointact eval`` (simulators per batched inference). The server
always runs batches of one, so the default is 1: the two sides then run the same arithmetic. With
larger evaluation batches the float rounding of the batched GEMMs differs in the last bits, which can
move an episode's end by a step (measured on the demo checkpoint: 29/30 seeds identical at
``--batch-envs 10``, the other one step apart; identical at 1).
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from pathlib import Path

from pointact.client import WebsocketClientPolicy
from pointact.client.runtime import run_episode
from pointact.envs.metaworld import DEMO_TASKS, MetaWorldEnv, MetaWorldEnvConfig
from pointact.serve.process import ServerProcess, python_module_argv

logger = logging.getLogger("served_vs_eval")


def run_eval(args: argparse.Namespace, out: Path) -> dict:
    """``pointact eval`` in a subprocess; returns its ``results.json``."""
    argv = python_module_argv("pointact.cli.main", "eval", args.checkpoint, "--env", "metaworld",
                              "--tasks", ",".join(args.tasks), "--episodes", str(args.episodes),
                              "--max-steps", str(args.max_steps), "--batch-envs", str(args.batch_envs),
                              "--videos", "0", "--out", str(out / "eval"), "--no-progress")
    logger.info("running %s", " ".join(argv))
    subprocess.run(argv, check=True)
    return json.loads((out / "eval" / "results.json").read_text())


def run_served(args: argparse.Namespace, evaluated: dict) -> dict[str, list[dict]]:
    """The evaluated seeds again, each in a fresh env, through a real ``pointact serve`` process."""
    argv = python_module_argv("pointact.cli.main", "serve", args.checkpoint, "--port", "0")
    if args.threads:
        argv += ["--threads", str(args.threads)]
    served: dict[str, list[dict]] = {}
    env_settings = {k: v for k, v in evaluated["env"].items() if k in MetaWorldEnvConfig.__dataclass_fields__}
    with ServerProcess(argv, ready_timeout_s=300) as srv, WebsocketClientPolicy(
        "127.0.0.1", srv.port, wait_timeout_s=30
    ) as client:
        meta = client.get_server_metadata()
        schema = meta["observation_schema"]
        # render exactly what the checkpoint reads: its VLM views and the cameras of its cloud
        cameras = tuple(dict.fromkeys([*schema["images"]["cameras"], *schema.get("depths", {}).get("cameras", [])]))
        logger.info("server asks for cameras %s (processor: VLM views %s, cloud %s)", cameras,
                    meta["processor"]["image_cameras"], meta["processor"]["depth_cameras"])
        for task, rec in evaluated["tasks"].items():
            served[task] = []
            for seed in rec["seeds"]:
                env = MetaWorldEnv(MetaWorldEnvConfig(**{**env_settings, "task": task, "cameras": cameras}))
                try:
                    result = run_episode(client, env, seed=seed, max_steps=evaluated["max_episode_steps"],
                                         replan_every=int(meta["n_action_steps"]))
                finally:
                    env.close()
                served[task].append({"seed": seed, "success": bool(result["success"]), "steps": int(result["steps"])})
                logger.info("%s seed %d: served success=%s steps=%d", task, seed, result["success"], result["steps"])
    return served


def compare(evaluated: dict, served: dict[str, list[dict]]) -> tuple[list[dict], str]:
    rows = []
    for task, rec in evaluated["tasks"].items():
        for seed, ok, steps, s in zip(rec["seeds"], rec["success_per_episode"], rec["steps_per_episode"], served[task]):
            rows.append({"task": task, "seed": seed, "eval_success": bool(ok), "eval_steps": int(steps),
                         "served_success": s["success"], "served_steps": s["steps"],
                         "same": bool(ok) == s["success"] and int(steps) == s["steps"]})
    lines = [f"{'task':<22} {'seed':>8}  {'eval':>12}  {'served':>12}  same", "-" * 66]
    for r in rows:
        ev = f"{'ok' if r['eval_success'] else 'fail'} {r['eval_steps']:>4}"
        sv = f"{'ok' if r['served_success'] else 'fail'} {r['served_steps']:>4}"
        lines.append(f"{r['task']:<22} {r['seed']:>8}  {ev:>12}  {sv:>12}  {'yes' if r['same'] else 'NO'}")
    same = sum(r["same"] for r in rows)
    lines.append("-" * 66)
    lines.append(f"identical outcome and length on {same}/{len(rows)} seeds; success eval "
                 f"{sum(r['eval_success'] for r in rows)}/{len(rows)}, served {sum(r['served_success'] for r in rows)}/{len(rows)}")
    return rows, "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a checkpoint directory (config.json, model.safetensors, processor.json)")
    parser.add_argument("--tasks", type=lambda s: [t for t in s.split(",") if t], default=list(DEMO_TASKS))
    parser.add_argument("--episodes", type=int, default=5, help="evaluation seeds per task")
    parser.add_argument("--max-steps", type=int, default=250, help="episode step limit (the demo evaluates 250)")
    parser.add_argument("--batch-envs", type=int, default=1,
                        help="pointact eval: simulators per batched inference (1 = the server's batch of one)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads of the server")
    parser.add_argument("--out", default=None, help="output directory (default: <checkpoint>/served_vs_eval)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    out = Path(args.out or Path(args.checkpoint) / "served_vs_eval")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    evaluated = run_eval(args, out)
    t1 = time.perf_counter()
    served = run_served(args, evaluated)
    t2 = time.perf_counter()
    rows, table = compare(evaluated, served)
    (out / "served_vs_eval.json").write_text(json.dumps(
        {"checkpoint": args.checkpoint, "rows": rows, "eval_s": t1 - t0, "served_s": t2 - t1,
         "max_episode_steps": evaluated["max_episode_steps"], "n_action_steps": evaluated["n_action_steps"]},
        indent=2))
    sys.stdout.write(table + f"\neval {t1 - t0:.0f} s, served {t2 - t1:.0f} s; {out / 'served_vs_eval.json'}\n")
    return 0 if all(r["same"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
