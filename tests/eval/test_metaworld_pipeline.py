"""The whole path at toy size against the real simulator: collect -> train -> evaluate.

Uses a task outside the demo suite, so it also shows the pipeline takes any Meta-World task.
"""

from __future__ import annotations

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

pytestmark = pytest.mark.sim

TASK = "coffee-button"  # not in the demo suite


def test_collect_train_evaluate_end_to_end(tmp_path):
    from pointact.data.store import EpisodeStore
    from pointact.envs.collect import collect_metaworld
    from pointact.eval.metaworld import evaluate_metaworld, format_results_table
    from pointact.train.experiments import get_config
    from pointact.train.trainer import train

    assert TASK not in DEMO_TASKS
    env_cfg = MetaWorldEnvConfig(image_size=64, cameras=("corner4", "topview"))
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
    res = evaluate_metaworld(ckpt, [TASK], 1, out_dir=out, max_episode_steps=24, videos_per_task=1,
                             progress=False)
    r = res["tasks"][TASK]
    assert r["trials"] == 1 and r["seeds"] == [EVAL_SEED_BASE]
    assert 1 <= r["steps_per_episode"][0] <= 24
    assert 0.0 <= r["ci_low"] <= r["rate"] <= r["ci_high"] <= 1.0
    saved = json.loads((out / "results.json").read_text())
    assert saved["tasks"][TASK]["success_per_episode"] == r["success_per_episode"]
    assert saved["env"]["image_size"] == 64, "eval must use the cameras / image size the data was recorded with"
    assert (out / "success.png").is_file() and len(r["videos"]) == 1
    assert TASK in format_results_table(res)


def test_expert_through_the_harness_solves_an_arbitrary_task(tmp_path):
    """The harness's rollout / statistics logic with a known-good controller (the scripted expert)."""
    from pointact.eval.metaworld import EvalConfig, evaluate_chunk_fn, expert_chunk_fn

    cfg = EvalConfig(tasks=("plate-slide",), episodes_per_task=2, batch_envs=2, videos_per_task=0,
                     env=MetaWorldEnvConfig(image_size=32, cameras=("corner4",)))
    res = evaluate_chunk_fn(expert_chunk_fn(1), cfg, n_action_steps=1, progress=False, label="expert")
    assert res["tasks"]["plate-slide"]["successes"] == 2
    # a do-nothing controller never succeeds and runs to the step limit
    cfg_short = EvalConfig(tasks=("plate-slide",), episodes_per_task=2, batch_envs=2, videos_per_task=0,
                           env=MetaWorldEnvConfig(image_size=32, cameras=("corner4",), max_episode_steps=16))
    res0 = evaluate_chunk_fn(lambda obs, envs: np.zeros((len(envs), 8, 4), np.float32), cfg_short,
                             n_action_steps=4, progress=False, label="zeros")
    assert res0["tasks"]["plate-slide"]["successes"] == 0
    assert res0["tasks"]["plate-slide"]["steps_per_episode"] == [16, 16]


@pytest.mark.slow
@pytest.mark.parametrize("task", all_task_names())
def test_every_task_renders_a_cloud_and_its_expert_moves(task):
    from metaworld.policies import ENV_POLICY_MAP

    env = MetaWorldEnv(MetaWorldEnvConfig(task=task, image_size=64, points=True))
    try:
        obs, info = env.reset(seed=3)
        assert len(obs["points"]) > 50 and info["instruction"]
        expert = ENV_POLICY_MAP[f"{task}-v3"]()
        start = obs["state"][:3].copy()
        for _ in range(10):
            obs, *_ = env.step(expert.get_action(env.expert_obs), render=False)
        assert np.linalg.norm(obs["state"][:3] - start) > 1e-3
    finally:
        env.close()
