"""The keyframe oracle on LIBERO: do the keyframes the classification head learns replay to success?

For each ``(task, seed)`` :func:`pointact.eval.keyframe_oracle.libero_oracle_episode` draws the
layout (the collector's draw), runs the scripted expert without cameras, picks its keyframes by the
collector's rule and replays their poses from the same drawn state through the LIBERO OSC executor,
as ``pointact eval --env libero`` runs a classification-head checkpoint. A replay that fails marks a
ceiling on what a learned keyframe head can reach.

    python benchmarks/libero_keyframe_oracle.py --suite object --seeds 2 --out oracle.json
    python benchmarks/libero_keyframe_oracle.py --suite object --bend-tol-cm 0 --post-success-steps 0  # the older rule

Seeds are the collector's training range (``seed + task_id * SEED_STRIDE_PER_TASK + k``), so the
layouts are those ``pointact collect libero`` draws. No camera is rendered.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections import Counter
from pathlib import Path


def main() -> None:
    from pointact.envs.libero.env import LiberoEnv, LiberoEnvConfig, canonical_suite
    from pointact.envs.pool import SEED_STRIDE_PER_TASK
    from pointact.eval.keyframe_oracle import libero_oracle_episode

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", default="object")
    ap.add_argument("--tasks", default="", help="comma-separated task indices (default: all 10)")
    ap.add_argument("--seeds", type=int, default=2, help="layouts per task")
    ap.add_argument("--seed", type=int, default=0, help="the collector's first seed")
    ap.add_argument("--bend-tol-cm", type=float, default=None,
                    help="path-bend tolerance of the keyframe rule (default: the collector's; 0 = pauses and "
                         "gripper changes only, the importer's rule)")
    ap.add_argument("--post-success-steps", type=int, default=None,
                    help="expert steps recorded past the first success (default: the collector's)")
    ap.add_argument("--out", default="", help="JSON of every episode")
    args = ap.parse_args()
    suite = canonical_suite(args.suite)
    tasks = [int(t) for t in args.tasks.split(",")] if args.tasks else list(range(10))
    bend = None if args.bend_tol_cm is None else args.bend_tol_cm / 100.0
    records = []
    t_all = time.perf_counter()
    for task_id in tasks:
        env = LiberoEnv(LiberoEnvConfig(suite=suite, task_id=task_id, cameras=("agentview",), image_size=128))
        try:
            for k in range(args.seeds):
                t0 = time.perf_counter()
                rec = libero_oracle_episode(env, args.seed + task_id * SEED_STRIDE_PER_TASK + k, bend,
                                            args.post_success_steps)
                rec = {k2: rec[k2] for k2 in ("task_id", "seed", "expert_success", "expert_steps", "rule_keyframes",
                                               "success", "steps", "outcome") if k2 in rec}
                rec["wall_s"] = round(time.perf_counter() - t0, 1)
                records.append(rec)
                print(json.dumps(rec), flush=True)
        finally:
            env.close()
    print(f"\n{suite}, keyframe rule bend {args.bend_tol_cm if bend is not None else 'default'} cm, post-success "
          f"steps {args.post_success_steps if args.post_success_steps is not None else 'default'}")
    print("| task | expert | keyframe replay | keyframes (mean) | outcomes |\n| --- | --- | --- | --- | --- |")
    for task_id in tasks:
        rs = [r for r in records if r["task_id"] == task_id]
        ok = [r for r in rs if r["expert_success"]]
        n_kf = sum(len(r["rule_keyframes"]) for r in ok) / max(len(ok), 1)
        outcomes = ", ".join(f"{o} {n}" for o, n in Counter(r["outcome"] for r in ok).items())
        print(f"| {task_id} | {len(ok)}/{len(rs)} | {sum(r['success'] for r in ok)}/{len(ok)} | {n_kf:.1f} | {outcomes} |")
    ok = [r for r in records if r["expert_success"]]
    print(f"| all | {len(ok)}/{len(records)} | {sum(r['success'] for r in ok)}/{len(ok)} | | |")
    print(f"{time.perf_counter() - t_all:.0f} s on {platform.processor() or platform.machine()}")
    if args.out:
        Path(args.out).write_text(json.dumps({"suite": suite, "bend_tol_cm": args.bend_tol_cm,
                                              "post_success_steps": args.post_success_steps,
                                              "records": records}, indent=2))


if __name__ == "__main__":
    main()
