"""Keyframe control against the real simulator: the actor protocol, failures as outcomes, and a
CI-size collect -> train (classification head, KeyframeDataset) -> evaluate run."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")

from pointact.envs.metaworld import EVAL_SEED_BASE, MetaWorldEnvConfig
from pointact.eval.stats import wilson_interval

pytestmark = pytest.mark.sim

ENV = MetaWorldEnvConfig(image_size=32, cameras=("corner4",), max_episode_steps=200)


def test_expert_keyframes_through_the_actor_solve_pick_place():
    """The expert's own discovered keyposes, replayed by KeyframeActor + MetaWorldExecutor, solve the
    task: the rule and the executor compose (the upper bound of the learned keyframe policy)."""
    from pointact.envs.metaworld import MetaWorldEnv
    from pointact.envs.metaworld.collect import record_expert_episode
    from pointact.envs.metaworld.keyframes import metaworld_keyframe_poses, metaworld_keyframes
    from pointact.eval.keyframe import KeyframeActor, expert_keypose_fn
    from pointact.eval.rollout import rollout

    seeds = [EVAL_SEED_BASE + 7, EVAL_SEED_BASE + 8]
    env = MetaWorldEnv(MetaWorldEnvConfig(task="pick-place", render_depth=False, image_size=32, cameras=("corner4",)))
    keyposes = {}
    for i, s in enumerate(seeds):
        ep = record_expert_episode(env, s, post_success_steps=8)
        poses = metaworld_keyframe_poses(ep.state, ep.action)
        keyposes[i] = [poses[k] for k in metaworld_keyframes(ep.state, ep.action)]
    env.close()
    actor = KeyframeActor(expert_keypose_fn(keyposes))
    envs = [MetaWorldEnv(replace_env(ENV, "pick-place")) for _ in seeds]
    try:
        records = rollout(envs, seeds, actor, task="pick-place", record_video=1)
        plain = envs[0].render_rgb()
        drawn = actor.annotate_frame(0, plain, envs[0])
    finally:
        for e in envs:
            e.close()
    assert all(r.success for r in records), [r.info for r in records]
    assert all(2 <= r.info["keyframes"] <= 8 and not r.info["executor_failures"] for r in records)
    assert len(records[0].frames) == records[0].steps and records[1].frames is None
    # the drawn target (ring + anchor-free) changes pixels of the recorded frames
    assert records[0].frames[0].dtype == np.uint8 and (drawn != plain).any()


def test_executor_errors_end_the_episode_as_a_failure_not_a_crash():
    from pointact.envs.metaworld import MetaWorldEnv
    from pointact.eval.keyframe import KeyframeActor
    from pointact.eval.rollout import rollout

    def far_away(observations):  # a pose 1 m behind the robot's workspace
        return np.tile(np.array([0.0, 2.0, 0.2, 0, 0, 0, 1], np.float32), (len(observations), 1)), None

    actor = KeyframeActor(far_away)
    envs = [MetaWorldEnv(replace_env(ENV, "push")) for _ in range(2)]
    try:
        records = rollout(envs, [EVAL_SEED_BASE, EVAL_SEED_BASE + 1], actor, task="push")
    finally:
        for e in envs:
            e.close()
    for r in records:
        assert not r.success and r.steps == 1
        (fail,) = r.info["executor_failures"]
        assert fail["kind"] == "outside_workspace" and "outside the hand's workspace" in fail["message"]
        assert r.info["aborted"] and r.info["abort_reason"] == "executor: outside_workspace"
        assert r.info["keyframes"] == 1


def test_collect_train_evaluate_keyframe_path(tmp_path):
    from pointact.data.store import EpisodeStore
    from pointact.envs.metaworld.collect import collect_metaworld
    from pointact.eval import evaluate
    from pointact.eval.keyframe import format_keyframe_table
    from pointact.eval.rollout import EvalProtocol
    from pointact.train.experiments import get_config
    from pointact.train.trainer import train

    env_cfg = MetaWorldEnvConfig(image_size=64, cameras=("corner4", "topview"))
    store = tmp_path / "episodes"
    collect_metaworld(["pick-place"], 2, store, workers=1, seed=0, env=env_cfg, progress=False)
    s = EpisodeStore(store)
    assert {"keyframe", "keyframe_pose"} <= set(s.extra_keys())
    assert s.lowdim("extra/keyframe").sum() >= 4  # grasp + last frame per episode at least
    from pointact.cli.inspect import _keyframe_summary

    shown = _keyframe_summary(s)
    assert shown["source"] == "stored" and min(shown["per_episode"]) >= 2

    cfg = get_config("metaworld_demo_keyframe", {
        "data.root": str(store), "output_dir": str(tmp_path / "run"), "vlm_cache_dir": "",
        "schedule.warmup_steps": "1", "global_batch_size": "4", "num_workers": "0",
        "log_every": "1", "ckpt_every": "4", "logger": "none", "steps": "4",
    })
    result = train(cfg)
    assert result.step == 4 and np.isfinite(result.metrics["train/loss"])

    out = tmp_path / "eval"
    protocol = EvalProtocol(episodes_per_task=2, max_steps=40, parallel_envs=2, first_seed=EVAL_SEED_BASE)
    res = evaluate(result.last_checkpoint, "metaworld", ["pick-place"], protocol, out_dir=out, progress=False)
    r = res["tasks"]["pick-place"]
    assert r["trials"] == 2 and r["seeds"] == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1]
    assert all(k >= 1 for k in r["keyframes_per_episode"]) and r["keyframes_per_episode"] == [
        e["keyframes"] for e in res["episodes"]]
    assert len(res["episodes"][0]["targets"][0]) == 4 and all(1 <= e["steps"] <= 40 for e in res["episodes"])
    # the row is what its episodes say: successes counted, the rate and its Wilson interval from them
    assert r["successes"] == sum(r["success_per_episode"]) and r["rate"] == r["successes"] / r["trials"]
    assert (r["ci_low"], r["ci_high"]) == pytest.approx(wilson_interval(r["successes"], r["trials"]))
    saved = json.loads((out / "results.json").read_text())
    assert saved["control"] == "keyframe" and saved["tasks"]["pick-place"]["executor_failures"] == r["executor_failures"]
    assert len(r["videos"]) == 1 and (out / "success.png").is_file()
    assert "kf/ep" in format_keyframe_table(res)

    # the documented way from outside: `pointact eval <checkpoint>` picks keyframe control for this head
    import contextlib
    import io

    from pointact.cli.main import main as cli_main

    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = cli_main(["eval", str(result.last_checkpoint), "--tasks", "pick-place", "--episodes", "2",
                       "--max-steps", "40", "--out", str(tmp_path / "cli_eval"), "--no-progress"])
    assert rc == 0 and "kf/ep" in printed.getvalue()
    cli = json.loads((tmp_path / "cli_eval" / "results.json").read_text())
    assert cli["control"] == "keyframe" and cli["episodes"] == saved["episodes"]

    # two tasks over two worker processes: the episodes (with every predicted target) of one process
    import torch

    two = ["pick-place", "push"]
    protocol = EvalProtocol(episodes_per_task=1, max_steps=30, parallel_envs=1, first_seed=EVAL_SEED_BASE)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = evaluate(result.last_checkpoint, "metaworld", two, protocol, progress=False)
    finally:
        torch.set_num_threads(threads)
    spread = evaluate(result.last_checkpoint, "metaworld", two, protocol, progress=False, workers=2)
    assert spread["workers"] == 2 and list(spread["tasks"]) == two
    assert spread["episodes"] == one["episodes"] and all(e["targets"] for e in one["episodes"])


def test_actor_reads_only_the_active_envs_of_a_step_observations_loop():
    """The shared loop's contract: ``observations.active`` are running, finished rows are None,
    ``observations.state(i)`` does not render; the actor must neither touch finished rows nor render
    envs that do not need a prediction."""
    from pointact.envs.metaworld import MetaWorldEnv
    from pointact.eval.keyframe import KeyframeActor

    class Obs(list):
        def __init__(self, rows, active):
            super().__init__(rows)
            self.active, self.reads = list(active), []

        def __getitem__(self, i):
            self.reads.append(i)
            return list.__getitem__(self, i)

        def state(self, i):
            return list.__getitem__(self, i)["state"]

    envs = [MetaWorldEnv(replace_env(ENV, "reach")) for _ in range(2)]
    try:
        first = [env.reset(seed=EVAL_SEED_BASE + k)[0] for k, env in enumerate(envs)]
        actor = KeyframeActor(lambda obs: (np.tile([0.0, 0.7, 0.25, 0, 0, 0, 1], (len(obs), 1)), None))
        actor.reset(2)
        step0 = Obs(first, [0, 1])
        a0 = actor.act(step0, envs)
        assert a0.shape == (2, 4) and sorted(step0.reads) == [0, 1]  # both predicted once
        step1 = Obs([envs[0].observe(render=False), None], [0])  # env 1 finished
        a1 = actor.act(step1, envs)
        assert step1.reads == [] and np.abs(a1[0, :3]).max() > 0  # moving, nothing rendered or read
        assert actor.episode_info(0)["keyframes"] == 1 and actor.episode_info(1)["keyframes"] == 1
    finally:
        for env in envs:
            env.close()


def replace_env(cfg, task):
    from dataclasses import replace

    return replace(cfg, task=task)
