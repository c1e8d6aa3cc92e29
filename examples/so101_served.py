"""The simulated SO-101 served as the real arm is: ``pointact serve`` + the SO-100 bridge's observation layout.

The arm is :class:`pointact.envs.so101.robot.SimulatedSOFollower` (LeRobot's robot interface:
``"<joint>.pos"`` in degrees / gripper 0..100, the front camera's RGB and its depth as uint16 millimetres
under ``front_depth``); every observation and action goes through the functions of
``examples/lerobot_so100_bridge.py`` (``read_observation``, ``to_server_observation``,
``to_robot_action``) to a real ``pointact serve`` process, exactly as on the real arm.

1. ``pointact eval CKPT --env so101`` (a subprocess, one simulator per batched inference) writes the
   seeds, per-episode success and step counts;
2. the same seeds through the bridge and the server, synchronously (a new chunk every
   ``n_action_steps`` steps): the outcome and length must be the same on every seed;
3. ``--async`` also runs them with asynchronous execution (``AsyncChunkBroker``: the next chunk
   requested at row ``--request-at`` while the current one executes, at ``--control-hz``, with
   ``--delay-ms`` of added round-trip latency), switched and blended; a table of success, steps, time
   blocked on the server and the mean squared jerk of the joint trajectory (degrees per step³,
   squared) and of the commanded targets.

    python examples/so101_served.py outputs/so101/scratch_50/train/checkpoints/last --episodes 10 --async \\
        --out outputs/so101_served

Exit code 1 if a synchronous seed differs from the evaluation.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
from pathlib import Path
from typing import Any

import lerobot_so100_bridge as bridge
import numpy as np

from pointact.client import AsyncConfig, WebsocketClientPolicy
from pointact.client.runtime import DelayedPolicy, mean_squared_jerk, run_episode
from pointact.envs.so101 import SO101_INSTRUCTION, SO101Env, SO101EnvConfig
from pointact.envs.so101.robot import SimulatedSOFollower
from pointact.serve.process import ServerProcess, python_module_argv

logger = logging.getLogger("so101_served")
MODES = ("sync", "async-switch", "async-blend")


class BridgedSO101:
    """The simulated arm seen through the bridge, with the env interface ``run_episode`` drives:
    ``reset(seed)`` / ``step(chunk row)`` return the server's observation built by the bridge."""

    def __init__(self, robot: SimulatedSOFollower, cfg: bridge.BridgeConfig):
        self.robot, self.cfg = robot, cfg
        bridge.check_joints(robot, cfg)

    def _observation(self) -> dict[str, Any]:
        return bridge.to_server_observation(bridge.read_observation(self.robot, self.cfg), self.cfg)

    def reset(self, seed: int | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        self.robot.reset(int(seed or 0))
        return self._observation(), {"seed": seed}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        self.robot.send_action(bridge.to_robot_action(action, self.cfg))
        done = self.robot.done
        return self._observation(), float(self.robot.success), done, False, {"success": self.robot.success}


def bridge_config(robot: SimulatedSOFollower, async_config: AsyncConfig | None = None) -> bridge.BridgeConfig:
    """The bridge's config for the simulated arm: its cameras' calibration (the MuJoCo model's), LeRobot's
    joints in the robot's order, the scene's instruction."""
    cams = {c: bridge.CameraParams(p["K_cam"], p["T_world_cam"], depth=p["depth"])
            for c, p in robot.camera_params().items()}
    kw = {"async_config": async_config} if async_config is not None else {}
    return bridge.BridgeConfig(cams, SO101_INSTRUCTION, joints=bridge.robot_joints(robot), control_hz=robot.env.fps,
                               **kw)


def run_eval(checkpoint: str, episodes: int, max_steps: int, out: Path) -> dict:
    """``pointact eval --env so101`` in a subprocess, batches of one (the server's arithmetic); its results."""
    argv = python_module_argv("pointact.cli.main", "eval", checkpoint, "--env", "so101", "--episodes", str(episodes),
                              "--max-steps", str(max_steps), "--batch-envs", "1", "--videos", "0",
                              "--out", str(out / "eval"), "--no-progress")
    logger.info("running %s", " ".join(argv))
    subprocess.run(argv, check=True)
    return json.loads((out / "eval" / "results.json").read_text())


def run_served(port: int, seeds: list[int], max_steps: int, mode: str = "sync", *, request_at: int = 2,
               blend_weights: tuple[float, ...] = (0.25, 0.5, 0.75), delay_ms: float = 0.0,
               image_size: int = 128) -> list[dict[str, Any]]:
    """Every seed through the bridge and the server at ``port``, one fresh simulator per episode."""
    rows = []
    with WebsocketClientPolicy("127.0.0.1", port, wait_timeout_s=30) as client:
        meta = client.get_server_metadata()
        policy: Any = client if not delay_ms else DelayedPolicy(client, delay_ms / 1e3)
        async_cfg = None if mode == "sync" else AsyncConfig(request_at=request_at, overlap=mode.split("-")[1],
                                                              blend_weights=blend_weights)
        for seed in seeds:
            env = SO101Env(SO101EnvConfig(image_size=image_size))
            try:
                robot = SimulatedSOFollower(env)
                bridged = BridgedSO101(robot, bridge_config(robot))
                res = run_episode(policy, bridged, seed=seed, max_steps=max_steps,
                                  replan_every=int(meta["n_action_steps"]), async_config=async_cfg,
                                  control_period_s=None if mode == "sync" else 1.0 / env.fps)
            finally:
                env.close()
            rows.append({"seed": seed, "mode": mode, "success": bool(res["success"]), "steps": int(res["steps"]),
                         "wait_s": res["wait_s"], "requests": res["requests"],
                         "joint_jerk": mean_squared_jerk(res["states"][:, :5]),
                         "action_jerk": mean_squared_jerk(res["actions"][:, :5]),
                         "discarded": int(res["stats"].get("discarded_stale", 0)
                                          + res["stats"].get("discarded_mismatched", 0))})
            logger.info("%s seed %d: success=%s steps=%d", mode, seed, res["success"], res["steps"])
    return rows


def compare(evaluated: dict, served: list[dict]) -> list[dict]:
    """Per seed: the evaluation's and the served outcome and length, and whether they are the same."""
    (rec,) = evaluated["tasks"].values()
    return [{"seed": seed, "eval_success": bool(ok), "eval_steps": int(steps), "served_success": s["success"],
             "served_steps": s["steps"], "same": bool(ok) == s["success"] and int(steps) == s["steps"]}
            for seed, ok, steps, s in zip(rec["seeds"], rec["success_per_episode"], rec["steps_per_episode"], served)]


def jerk_table(rows: list[dict]) -> str:
    """Markdown: per mode success, steps, blocked time, joint and action jerk, discarded replies."""
    lines = ["| mode | success | steps / episode | blocked s / episode | joint jerk (deg/step³)² | "
             "action jerk (deg/step³)² | discarded |", "|---|---|---|---|---|---|---|"]
    for mode in dict.fromkeys(r["mode"] for r in rows):
        r = [x for x in rows if x["mode"] == mode]
        lines.append(f"| {mode} | {sum(x['success'] for x in r)}/{len(r)} | {np.mean([x['steps'] for x in r]):.0f} | "
                     f"{np.mean([x['wait_s'] for x in r]):.2f} | {np.mean([x['joint_jerk'] for x in r]):.3f} | "
                     f"{np.mean([x['action_jerk'] for x in r]):.3f} | {sum(x['discarded'] for x in r)} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a checkpoint directory trained on so101 (6 joints)")
    parser.add_argument("--episodes", type=int, default=5, help="evaluation seeds")
    parser.add_argument("--max-steps", type=int, default=100, help="episode step limit (the so101 protocol's)")
    parser.add_argument("--async", dest="run_async", action="store_true", help="also the asynchronous modes")
    parser.add_argument("--request-at", type=int, default=2, help="async: chunk row at which the next is requested")
    parser.add_argument("--delay-ms", type=float, default=100.0, help="async: added round-trip latency")
    parser.add_argument("--out", default=None, help="output directory (default: <checkpoint>/so101_served)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    out = Path(args.out or Path(args.checkpoint) / "so101_served")
    out.mkdir(parents=True, exist_ok=True)
    evaluated = run_eval(args.checkpoint, args.episodes, args.max_steps, out)
    (rec,) = evaluated["tasks"].values()
    argv = python_module_argv("pointact.cli.main", "serve", args.checkpoint, "--port", "0")
    with ServerProcess(argv, ready_timeout_s=300) as srv:
        served = run_served(srv.port, rec["seeds"], args.max_steps)
        rows = compare(evaluated, served)
        modes = [m for m in MODES[1:] if args.run_async]
        timed = [r for m in modes for r in run_served(srv.port, rec["seeds"], args.max_steps, m,
                                                      request_at=args.request_at, delay_ms=args.delay_ms)]
    same = sum(r["same"] for r in rows)
    report = [f"served = eval on {same}/{len(rows)} seeds (eval success {sum(r['eval_success'] for r in rows)}, "
              f"served {sum(r['served_success'] for r in rows)})"]
    if timed:
        report.append(jerk_table(served + timed))
    (out / "so101_served.json").write_text(json.dumps({"rows": rows, "modes": served + timed}, indent=2))
    sys.stdout.write("\n".join(report) + "\n")
    return 0 if same == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
