"""Expert collection into the episode store (real simulator, real store)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("metaworld")

from pointact.envs.metaworld import EVAL_SEED_BASE, MetaWorldEnv, MetaWorldEnvConfig
from pointact.envs.metaworld.collect import CollectConfig, collect_metaworld, record_expert_episode

pytestmark = pytest.mark.sim


def test_expert_episode_replays_to_the_same_success():
    """An episode is reproducible from (task, seed): replaying its actions succeeds again."""
    env = MetaWorldEnv(MetaWorldEnvConfig(task="button-press-topdown", image_size=32, cameras=("corner4",)))
    try:
        ep = record_expert_episode(env, seed=4)
        assert ep.success and ep.length == len(ep.state) == ep.images["corner4"].shape[0]
        env.reset(seed=4, render=False)
        states = [env.state()]
        success = False
        for a in ep.action:
            obs, _, terminated, _, info = env.step(a, render=False)
            states.append(obs["state"])
            success = info["success"]
        np.testing.assert_allclose(np.stack(states[:-1]), ep.state, atol=1e-5)
        assert success and terminated
    finally:
        env.close()


def test_collect_two_workers_writes_successful_seeded_episodes(tmp_path):
    from pointact.data.store import EpisodeStore

    env_cfg = MetaWorldEnvConfig(image_size=48, cameras=("corner4", "topview"))
    summary = collect_metaworld(["reach", "drawer-close"], 2, tmp_path / "store", workers=2, seed=7,
                                env=env_cfg, progress=False)
    assert summary["episodes_per_task"] == {"reach": 2, "drawer-close": 2}
    store = EpisodeStore(tmp_path / "store")
    assert len(store) == summary["steps"]
    tasks = [store.episode(e)["task"] for e in range(4)]
    seeds = [int(store.episode(e)["seed"]) for e in range(4)]
    assert tasks == ["reach", "reach", "drawer-close", "drawer-close"]
    assert seeds[:2] == [7, 8] and all(s < EVAL_SEED_BASE for s in seeds)
    # every seed up to the last kept one was rolled out once; the ones not kept are the expert's failures
    cfg = CollectConfig(tasks=("reach", "drawer-close"), episodes_per_task=2, seed=7, env=env_cfg)
    for ti, task in enumerate(cfg.tasks):
        first = next(iter(cfg.task_seeds(ti)))
        kept = [s for t, s in zip(tasks, seeds) if t == task]
        assert summary["expert_attempts"][task] == {"tried": kept[-1] - first + 1, "failed": kept[-1] - first + 1 - 2}
    frame = store.get_frame(3)
    assert frame["images"]["topview"].shape == (48, 48, 3) and frame["depths"]["corner4"].max() > 0.5
    # the stored first state of an episode is the env's reset state for that seed
    env = MetaWorldEnv(MetaWorldEnvConfig(task="drawer-close", image_size=48, cameras=("corner4",)))
    try:
        obs, _ = env.reset(seed=seeds[2], render=False)
    finally:
        env.close()
    np.testing.assert_allclose(store.episode(2)["state"][0], obs["state"], atol=1e-5)


def test_collect_config_rejects_eval_seeds_and_bad_tasks():
    with pytest.raises(ValueError, match="evaluation seeds"):
        CollectConfig(tasks=("push",), episodes_per_task=2, seed=EVAL_SEED_BASE - 5)
    with pytest.raises(ValueError, match="did you mean"):
        CollectConfig(tasks=("pusj",), episodes_per_task=2)
