"""The whole path at toy size against the real simulator: collect -> train -> evaluate.

Uses a task outside the demo suite, so it also shows the pipeline takes any Meta-World task.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

pytest.importorskip("metaworld")

from pointact.envs.metaworld import (
    DEMO_TASKS,
    EVAL_SEED_BASE,
    MetaWorldEnv,
    MetaWorldEnvConfig,
    all_task_names,
)
from pointact.eval.stats import wilson_interval

pytestmark = pytest.mark.sim

TASK = "coffee-button"  # not in the demo suite


def test_collect_train_evaluate_end_to_end(tmp_path):
    from pointact.data.store import EpisodeStore
    from pointact.envs.metaworld import METAWORLD_PROTOCOL
    from pointact.envs.metaworld.collect import collect_metaworld
    from pointact.eval import evaluate
    from pointact.eval.results import format_results_table
    from pointact.train.experiments import get_config
    from pointact.train.trainer import train

    assert TASK not in DEMO_TASKS
    env_cfg = MetaWorldEnvConfig(image_size=64, cameras=("corner4", "corner"))  # the demo recipe's
    store = tmp_path / "episodes"
    summary = collect_metaworld([TASK], 2, store, workers=1, seed=0, env=env_cfg, progress=False)
    assert summary["episodes"] == 2 and len(EpisodeStore(store)) == summary["steps"]

    cfg = get_config("metaworld_demo", {
        "data.root": str(store), "output_dir": str(tmp_path / "run"), "vlm_cache_dir": "",
        "schedule.warmup_steps": "1", "global_batch_size": "4", "num_workers": "0",
        "log_every": "1", "ckpt_every": "3", "logger": "none", "steps": "3",
    })
    result = train(cfg)
    assert result.step == 3 and np.isfinite(result.metrics["train/loss"])
    ckpt = result.last_checkpoint
    assert (ckpt / "config.json").is_file()

    out = tmp_path / "eval"
    protocol = dataclasses.replace(METAWORLD_PROTOCOL, episodes_per_task=1, max_steps=24, videos_per_task=1)
    res = evaluate(ckpt, "metaworld", [TASK], protocol, out_dir=out, progress=False)
    r = res["tasks"][TASK]
    assert r["trials"] == 1 and r["seeds"] == [EVAL_SEED_BASE]
    assert 1 <= r["steps_per_episode"][0] <= 24
    # the row is what its episodes say: successes counted, the rate and its Wilson interval from them
    assert r["successes"] == sum(r["success_per_episode"]) and r["rate"] == r["successes"] / r["trials"]
    assert (r["ci_low"], r["ci_high"]) == pytest.approx(wilson_interval(r["successes"], r["trials"]))
    saved = json.loads((out / "results.json").read_text())
    assert saved["tasks"][TASK]["success_per_episode"] == r["success_per_episode"]
    assert saved["env"]["image_size"] == 64, "eval must use the cameras / image size the data was recorded with"
    assert (out / "success.png").is_file() and len(r["videos"]) == 1
    assert TASK in format_results_table(res)
    assert saved["env"]["tasks"] == [TASK] and saved["protocol"]["max_steps"] == 24
    (episode,) = saved["episodes"]
    assert episode["seed"] == EVAL_SEED_BASE and episode["steps"] == r["steps_per_episode"][0]
    assert episode["chunks"] == -(-episode["steps"] // saved["protocol"]["n_action_steps"])

    # tasks spread over worker processes: the same episodes as one process at one thread, bit for bit
    import torch

    two = [TASK, "reach"]
    protocol = dataclasses.replace(METAWORLD_PROTOCOL, episodes_per_task=2, max_steps=12, videos_per_task=2,
                                   parallel_envs=2)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = evaluate(ckpt, "metaworld", two, protocol, out_dir=tmp_path / "one", progress=False)
    finally:
        torch.set_num_threads(threads)
    spread = evaluate(ckpt, "metaworld", two, protocol, out_dir=tmp_path / "spread", progress=False, workers=2)
    assert list(spread["tasks"]) == two and spread["workers"] == 2
    assert spread["episodes"] == one["episodes"] and len(one["episodes"]) == 4
    for task in two:  # the recorded videos hold every executed step's frame
        gifs = [sorted((tmp_path / run / "videos").glob(f"{task}*")) for run in ("one", "spread")]
        assert len(gifs[0]) == 2 and [g.name for g in gifs[0]] == [g.name for g in gifs[1]]
        assert all(a.read_bytes() == b.read_bytes() for a, b in zip(*gifs))


def test_expert_through_the_harness_solves_an_arbitrary_task(tmp_path):
    """The rollout loop / statistics with a known-good actor (the scripted expert), then a chunk
    function that does nothing: it never succeeds, runs to the step limit, replans every 4 steps."""
    from pointact.envs.metaworld import METAWORLD_PROTOCOL
    from pointact.eval import evaluate
    from pointact.eval.metaworld import ExpertActor
    from pointact.eval.rollout import ChunkActor, ChunkFunctionPolicy

    env = MetaWorldEnvConfig(image_size=32, cameras=("corner4",))
    protocol = dataclasses.replace(METAWORLD_PROTOCOL, episodes_per_task=2, parallel_envs=2, videos_per_task=0)
    res = evaluate(ExpertActor(), "metaworld", ["plate-slide"], protocol, env_config=env, progress=False, label="expert")
    assert res["tasks"]["plate-slide"]["successes"] == 2
    assert res["env"]["tasks"] == ["plate-slide"] and res["protocol"]["parallel_envs"] == 2
    seen: list[int] = []

    def zeros(observations):
        seen.append(len(observations))
        assert all("depths" in o for o in observations)  # replanning steps render the cameras
        return np.zeros((len(observations), 8, 4), np.float32)

    short = dataclasses.replace(protocol, max_steps=16)
    res0 = evaluate(ChunkActor(ChunkFunctionPolicy(zeros, 4)), "metaworld", ["plate-slide"], short, env_config=env,
                          progress=False, label="zeros", n_action_steps=4)
    assert res0["tasks"]["plate-slide"]["successes"] == 0
    assert res0["tasks"]["plate-slide"]["steps_per_episode"] == [16, 16]
    assert seen == [2, 2, 2, 2]  # both envs batched, a new chunk every 4 of the 16 steps
    assert [e["chunks"] for e in res0["episodes"]] == [4, 4] and res0["protocol"]["n_action_steps"] == 4


@pytest.mark.slow
@pytest.mark.parametrize("task", all_task_names())
def test_every_task_renders_a_cloud_and_its_expert_moves(task):
    from metaworld.policies import ENV_POLICY_MAP

    env = MetaWorldEnv(MetaWorldEnvConfig(task=task, image_size=64, points=True))
    try:
        obs, info = env.reset(seed=3)
        assert len(obs["points"]) > 25 and info["instruction"]  # a cloud, not an empty crop (sweep's 64 px: 49)
        expert = ENV_POLICY_MAP[f"{task}-v3"]()
        start = obs["state"][:3].copy()
        for _ in range(10):
            obs, *_ = env.step(expert.get_action(env.expert_obs), render=False)
        assert np.linalg.norm(obs["state"][:3] - start) > 1e-3
    finally:
        env.close()
