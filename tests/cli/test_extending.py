"""docs/extending.md end to end, from outside the package: the user's packages are ``examples/toy_policy``
(a policy) and ``examples/toy_reach`` (an environment and a dataset format), loaded only through
``POINTACT_PLUGINS`` and ``--env module:name``. The robot's recordings (its scripted expert) are
converted into an episode store, ``pointact inspect`` reads it, ``pointact train`` trains the toy policy
on it and ``pointact eval`` runs that checkpoint in the toy environment; the trained policy must reach
the far goal, which the same checkpoint with its MLP re-initialised does not."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from tests.cli.conftest import explain, run_cli

PLUGINS = "toy_policy"  # the experiment toy_mlp_reach; the environment comes in through --env
ENV = "toy_reach.env:toy-reach"
EPISODES, MAX_STEPS = 3, 20


def _evaluate(ckpt, out):
    proc = run_cli("eval", ckpt, "--env", ENV, "--episodes", EPISODES, "--batch-envs", EPISODES, "--max-steps",
                   MAX_STEPS, "--videos", "0", "--no-progress", "--out", out, plugins=PLUGINS)
    assert proc.returncode == 0, explain(proc)
    return json.loads((out / "results.json").read_text())


def test_own_dataset_format_trains_the_toy_policy_and_evaluates_in_the_toy_env(tmp_path, toy_policy_imported):
    from toy_reach.convert import convert, record
    from toy_reach.env import INSTRUCTIONS

    # 1. the dataset format: the robot's own recordings -> an episode store
    record(tmp_path / "recordings", episodes=3)
    store = tmp_path / "store"
    assert convert(tmp_path / "recordings", store) == 6
    proc = run_cli("inspect", store, "--json")
    assert proc.returncode == 0, explain(proc)
    summary = json.loads(proc.stdout[proc.stdout.index("{"):])
    assert summary["num_episodes"] == 6 and summary["success_rate"] == 1.0
    assert summary["metadata"]["cameras"] == ["front"] and summary["metadata"]["depth_unit"] == "mm"

    # 2. pointact train: the plugin's experiment on that store
    run = tmp_path / "run"
    proc = run_cli("train", "toy_mlp_reach", f"--data.root={store}", f"--output_dir={run}", "--steps=40",
                   "--log_every=1", "--no-progress", "--cpu", plugins=PLUGINS)
    assert proc.returncode == 0, explain(proc)
    losses = [json.loads(x)["train/mse"] for x in (run / "metrics.jsonl").read_text().splitlines() if "train/mse" in x]
    assert len(losses) == 40 and np.isfinite(losses).all()
    assert np.mean(losses[-5:]) < 0.1 * np.mean(losses[:5]), losses
    ckpt = run / "checkpoints" / "last"
    assert json.loads((ckpt / "config.json").read_text())["policy_type"] == "toy_mlp"

    # 3. pointact eval --env module:name
    res = _evaluate(ckpt, tmp_path / "eval")
    assert res["env"] == {"benchmark": "toy-reach", "tasks": ["near", "far"]}
    protocol = res["protocol"]
    assert (protocol["episodes_per_task"], protocol["max_steps"], protocol["parallel_envs"]) == (EPISODES, MAX_STEPS,
                                                                                                 EPISODES)
    assert protocol["n_action_steps"] == 2  # the checkpoint's replanning horizon
    assert [(e["task"], e["seed"]) for e in res["episodes"]] == [
        (task, 10_000 * t + k) for t, task in enumerate(("near", "far")) for k in range(EPISODES)]
    for e in res["episodes"]:
        assert e["instruction"] == INSTRUCTIONS[e["task"]] and e["chunks"] == -(-e["steps"] // 2)
    assert res["tasks"]["far"]["successes"] == EPISODES, res["tasks"]  # 0.2 m away: ~9 steps of full +x
    assert res["tasks"]["far"]["steps_per_episode"] == [e["steps"] for e in res["episodes"][EPISODES:]]

    # the same checkpoint with its MLP re-initialised (same processor, same normalisation) does not get there
    from pointact.policy import load_policy  # knows toy_mlp: the fixture imported the plugin here

    untrained_dir = tmp_path / "untrained"
    shutil.copytree(ckpt, untrained_dir)
    policy = load_policy(ckpt)
    for layer in policy.mlp:
        if hasattr(layer, "reset_parameters"):
            layer.reset_parameters()
    policy.save_pretrained(untrained_dir)
    untrained = _evaluate(untrained_dir, tmp_path / "eval_untrained")
    assert untrained["tasks"]["far"]["successes"] == 0, untrained["tasks"]


def test_the_store_refuses_frames_that_do_not_match_it(tmp_path):
    """What docs/extending.md says the writer checks: a missing camera key and a wrong shape, named."""
    from toy_reach.env import CAMERA, ToyReachEnv

    from pointact.data.store import EpisodeWriter, StoreMetadata

    obs, _ = ToyReachEnv("far").reset(seed=0)
    metadata = StoreMetadata(cameras=[CAMERA], has_depth=[CAMERA], state_dim=3, action_dim=3)
    with EpisodeWriter(tmp_path / "store", metadata) as writer:
        writer.begin_episode(obs["instruction"], task="far", seed=0)
        with pytest.raises(ValueError, match=r"missing obs\['T_world_cam'\]\['front'\]"):
            writer.add_frame({**obs, "T_world_cam": {}}, np.zeros(3))
        with pytest.raises(ValueError, match=r"obs\['depths'\]\['front'\] must be \(32, 32\)"):
            writer.add_frame({**obs, "depths": {CAMERA: obs["depths"][CAMERA][:16]}}, np.zeros(3))
        with pytest.raises(ValueError, match=r"action must be \(3,\)"):
            writer.add_frame(obs, np.zeros(4))
