"""Meta-World camera rendering: a colour pass + a depth-only pass vs one RGB-D pass, in one run.

For each demo task, an observation's images (RGB + depth of the demo's 128 x 128 ``corner4`` and
``topview``) are rendered both ways (alternating, after a warm-up) at ``--repeats`` steps of an
expert episode; the table gives the median milliseconds per observation and the ratio. The
images are compared on every step: the one-pass images must be the two-pass images bit for bit
(``render_mujoco_rgbd``'s contract), else the script fails.

    MUJOCO_GL=egl .venv/bin/python benchmarks/render.py
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np


def time_task(task: str, repeats: int) -> dict:
    """Median ms per observation, two passes vs one, along ``task``'s expert episode (seed 0)."""
    from metaworld.policies import ENV_POLICY_MAP

    from pointact.envs.base import render_mujoco_camera, render_mujoco_rgbd
    from pointact.envs.metaworld.env import _FLIPPED_CAMERAS, MetaWorldEnv
    from pointact.eval.demo import demo_env_config

    env = MetaWorldEnv(dataclasses.replace(demo_env_config(), task=task))
    expert = ENV_POLICY_MAP[f"{task}-v3"]()
    env.reset(seed=0)
    cams = [(env._cam_ids[c], c in _FLIPPED_CAMERAS) for c in env.cfg.cameras]
    args = (env._renderer, env._env.data)
    times: dict[str, list[float]] = {"two": [], "one": []}
    try:
        for r in range(repeats + 2):
            t0 = time.perf_counter()
            two = [(render_mujoco_camera(*args, i, env._far_m, False, flip),
                    render_mujoco_camera(*args, i, env._far_m, True, flip)) for i, flip in cams]
            t1 = time.perf_counter()
            one = [render_mujoco_rgbd(*args, i, env._far_m, flip) for i, flip in cams]
            t2 = time.perf_counter()
            if r >= 2:
                times["two"].append(1000 * (t1 - t0))
                times["one"].append(1000 * (t2 - t1))
            for (rgb_a, d_a), (rgb_b, d_b) in zip(two, one):
                if not (np.array_equal(rgb_a, rgb_b) and np.array_equal(d_a, d_b)):
                    raise SystemExit(f"{task}: the one-pass images differ from the two-pass images")
            env.step(np.clip(expert.get_action(env.expert_obs), -1, 1).astype(np.float32))
    finally:
        env.close()
    two_ms, one_ms = statistics.median(times["two"]), statistics.median(times["one"])
    return {"task": task, "two_pass_ms": two_ms, "one_pass_ms": one_ms, "ratio": two_ms / one_ms}


def main() -> int:
    from pointact.envs.metaworld import DEMO_TASKS

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "render.json")
    args = p.parse_args()
    rows = []
    print(f"{'task':22} {'two passes ms':>13} {'one pass ms':>11} {'ratio':>6}")
    for task in DEMO_TASKS:
        row = time_task(task, args.repeats)
        rows.append(row)
        print(f"{task:22} {row['two_pass_ms']:>13.1f} {row['one_pass_ms']:>11.1f} {row['ratio']:>5.2f}x", flush=True)
    ratio = statistics.median(r["ratio"] for r in rows)
    print(f"median ratio {ratio:.2f}x (medians of {args.repeats} observations per task; images identical)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"rows": rows, "median_ratio": ratio, "loadavg": os.getloadavg()[0]}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
