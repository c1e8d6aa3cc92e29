"""Served-request latency with and without frozen-VLM token reuse (``pointact serve --vlm-reuse-s``).

On rendered Meta-World frames, in process (the server's ``PolicyCheckpointRunner.infer``: preprocessing + VLM + expert), one
checkpoint, requests alternating between a runner that encodes the VLM every time and one that
reuses its tokens (same instruction, a new frame every request), after warm-up.
JSON to ``--out``.

    .venv/bin/python benchmarks/vlm_reuse.py outputs/demo/train/checkpoints/last --requests 20
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--requests", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--task", default="drawer-close", help="Meta-World task rendering the observations")
    parser.add_argument("--out", default="vlm_reuse.json")
    args = parser.parse_args()
    import torch

    from pointact.data.inference import InferencePolicy
    from pointact.serve.policy_runner import PolicyCheckpointRunner
    from pointact.serve.vlm_reuse import VLMTokenReuse

    torch.set_num_threads(args.threads)
    plain, reusing = (PolicyCheckpointRunner(InferencePolicy.from_checkpoint(args.checkpoint)) for _ in range(2))
    reusing.vlm_reuse = VLMTokenReuse(max_age_s=3600.0)
    cams = tuple(dict.fromkeys([*plain.spec.image_cameras, *plain.spec.depth_cameras]))
    from pointact.envs.metaworld import EVAL_SEED_BASE, MetaWorldEnv, MetaWorldEnvConfig

    env = MetaWorldEnv(MetaWorldEnvConfig(task=args.task, cameras=cams, image_size=args.image_size))
    current, _ = env.reset(seed=EVAL_SEED_BASE)
    rng = np.random.default_rng(0)

    def obs() -> dict:  # a fresh rendered frame (images, depths, state) per request, same instruction
        nonlocal current
        current, *_ = env.step(rng.uniform(-0.3, 0.3, 4).astype(np.float32))
        return current

    times: dict[str, list[float]] = {"encode_every_request": [], "reuse": []}
    for runner in (plain, reusing):  # warm-up
        runner.infer(obs())
    for _ in range(args.requests):
        for name, runner in (("encode_every_request", plain), ("reuse", reusing)):
            start = time.perf_counter()
            runner.infer(obs())
            times[name].append((time.perf_counter() - start) * 1e3)
    out = {name: {"p50_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95))} for name, v in times.items()}
    out["vlm_hits"], out["vlm_misses"] = reusing.vlm_reuse.hits, reusing.vlm_reuse.misses
    env.close()
    print(json.dumps(out, indent=2))
    with open(args.out, "w") as f:
        json.dump({"args": vars(args), **out, "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}, f, indent=2)


if __name__ == "__main__":
    main()
