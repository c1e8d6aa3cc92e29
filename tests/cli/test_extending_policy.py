"""docs/extending.md holds: a policy of another package (``examples/toy_policy``, three files, no change
to pointact) is registered by ``POINTACT_PLUGINS``, trained by ``pointact train`` and evaluated by ``pointact eval``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.cli.conftest import explain, run_cli

pytestmark = pytest.mark.sim


def _run(*args: str, plugins: bool = True, timeout: float = 300):
    return run_cli(*args, timeout=timeout, plugins="toy_policy" if plugins else None)


def test_a_policy_from_outside_the_package_trains_and_evaluates_through_the_cli(demo_dir, tmp_path):
    run = tmp_path / "run"
    # the demo's store and (warm) VLM feature cache: the toy reads the same tiny VLM
    proc = _run("train", "toy_mlp_metaworld", f"--data.root={demo_dir / 'episodes'}", f"--output_dir={run}",
                f"--vlm_cache_dir={demo_dir / 'vlm_cache'}", "--steps=40", "--global_batch_size=8", "--num_workers=0",
                "--schedule.warmup_steps=1", "--log_every=1", "--logger=none", "--cpu", "--data.augment.enabled=false")
    assert proc.returncode == 0, explain(proc)
    ckpt = run / "checkpoints" / "last"
    config = json.loads((ckpt / "config.json").read_text())
    assert config["policy_type"] == "toy_mlp" and config["hidden"] == 64 and "ptv3" not in config
    losses = [json.loads(x)["train/mse"] for x in (run / "metrics.jsonl").read_text().splitlines() if "train/mse" in x]
    assert len(losses) == 40 and np.isfinite(losses).all()
    assert np.mean(losses[-5:]) < 0.9 * np.mean(losses[:5]), losses  # it learns (one recorded episode)

    proc = _run("eval", ckpt, "--env", "metaworld", "--tasks", "reach", "--episodes", "2", "--max-steps", "5",
                "--videos", "0", "--batch-envs", "2", "--no-progress", "--out", tmp_path / "eval")
    assert proc.returncode == 0, explain(proc)
    reach = json.loads((tmp_path / "eval" / "results.json").read_text())["tasks"]["reach"]
    assert reach["trials"] == 2 and reach["steps_per_episode"] == [5, 5]

    # two tasks over two worker processes: the plugin is loaded there too, the records are one process's
    proc = _run("eval", ckpt, "--env", "metaworld", "--tasks", "reach,push", "--episodes", "2", "--max-steps", "5",
                "--videos", "0", "--batch-envs", "2", "--no-progress", "--workers", "2", "--out", tmp_path / "eval_w")
    assert proc.returncode == 0, explain(proc)
    spread = json.loads((tmp_path / "eval_w" / "results.json").read_text())
    assert spread["workers"] == 2 and list(spread["tasks"]) == ["reach", "push"]
    assert [e for e in spread["episodes"] if e["task"] == "reach"] == json.loads(
        (tmp_path / "eval" / "results.json").read_text())["episodes"]

    # without the plugin the checkpoint's policy_type is unknown, and the error says how to fix it
    proc = _run("eval", ckpt, "--tasks", "reach", "--episodes", "1", "--max-steps", "2", "--videos", "0",
                "--no-progress", "--out", tmp_path / "eval2", plugins=False)
    assert proc.returncode != 0 and "unknown policy_type 'toy_mlp'" in proc.stderr, explain(proc)
    assert "POINTACT_PLUGINS" in proc.stderr, explain(proc)


def test_the_toy_policy_works_through_the_policy_api(toy_policy_imported, tmp_path):
    """In-process: the plugin's classes behave as a policy (chunk, save / load round trip)."""
    import torch

    from pointact.policy import load_policy, make_policy
    from pointact.train.experiments import get_config

    cfg = toy_policy_imported.ToyMLPConfig(chunk_size=4, n_action_steps=2, state_dim=3, action_dim=2, vlm=None,
                                           vlm_token_dim=8, vlm_proj_dim=16, hidden=8)
    policy = make_policy(cfg).eval()
    assert type(policy).__name__ == "ToyMLPPolicy"
    batch = {"state": torch.randn(3, 3), "vlm_tokens": torch.randn(3, 5, 8)}
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (3, 4, 2) and torch.isfinite(chunk).all()
    policy.save_pretrained(tmp_path / "ckpt")
    back = load_policy(tmp_path / "ckpt").eval()
    assert back.config == cfg and type(back) is type(policy)
    torch.testing.assert_close(back.predict_action_chunk(batch), chunk)
    exp = get_config("toy_mlp_metaworld")  # the plugin's experiment: the demo's data and loop, another policy
    assert exp.policy.policy_type == "toy_mlp" and exp.data.resolve(exp.policy).use_points is False
