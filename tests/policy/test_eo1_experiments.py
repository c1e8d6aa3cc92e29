"""EO1 / EO1+Point outside the model: the named experiments, the policy server, and the
``pointact bench ablation`` rows at CI size (real Meta-World collection, training, evaluation)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from pointact.policy import EO1Config

from .test_eo1 import TINY, _cfg, tiny_dir  # noqa: F401 - the module-scoped tiny VLM fixture


@pytest.mark.parametrize("bench", ["libero_spatial", "rlbench10"])
def test_named_experiments_sit_beside_pointacts_runs(bench):
    from pointact.train.experiments import get_config

    ref = get_config(f"{bench}_pointact")
    for name, points in ((f"{bench}_eo1", False), (f"{bench}_eo1_point", True)):
        cfg = get_config(name)
        p = cfg.policy
        assert isinstance(p, EO1Config) and p.use_points is points and cfg.data.resolve(p).use_points is points
        assert p.vlm.freeze is False and p.vlm.model_path == ref.policy.vlm.model_path  # the same Qwen2.5-VL-3B
        assert p.vision_dtype == "bfloat16" and cfg.mixed_precision == "bf16" and cfg.gradient_checkpointing
        assert (cfg.steps, cfg.global_batch_size, cfg.optim, cfg.data.root) == (
            ref.steps, ref.global_batch_size, ref.optim, ref.data.root)
        assert p.chunk_size == ref.policy.chunk_size == cfg.data.resolve(p).chunk_size
        assert p.point_cloud == ref.policy.point_cloud and not cfg.vlm_cache_dir
        if points:
            assert p.ptv3.enc_channels[-1] == 768 and p.pretrained_ptv3_path == ref.policy.pretrained_ptv3_path
        json.loads(cfg.to_json())


def test_served_eo1_checkpoint_predicts_what_the_policy_predicts(tiny_dir, tmp_path):  # noqa: F811
    from pointact.data.config import DataConfig
    from pointact.data.inference import InferencePolicy
    from pointact.data.processor import build_processor
    from pointact.geometry import PointCloudConfig
    from pointact.policy import load_policy, make_policy
    from pointact.serve import PolicyCheckpointRunner, validate_observation
    from tests.serve.tiny_policy import make_observation

    cloud = PointCloudConfig(cameras=("corner4",), voxel_size_m=0.05, max_points=128)
    cfg = _cfg(tiny_dir, use_points=True, point_cloud=cloud)
    torch.manual_seed(0)
    InferencePolicy(make_policy(cfg), build_processor(cfg, DataConfig(vlm_cameras=("corner4",)))).save_pretrained(
        tmp_path / "ckpt")
    runner = PolicyCheckpointRunner(InferencePolicy.from_checkpoint(tmp_path / "ckpt"))
    obs = validate_observation(make_observation(np.random.default_rng(0), cameras=("corner4",), state_dim=3),
                               runner.spec)
    out = runner.infer(obs)
    assert out["actions"].shape == (cfg.chunk_size, cfg.action_dim) and np.isfinite(out["actions"]).all()
    policy = load_policy(tmp_path / "ckpt")
    expected = policy.predict_action_chunk(runner.make_batch(obs))[0].numpy()
    np.testing.assert_allclose(out["actions"], expected, rtol=1e-5, atol=1e-6)


@pytest.mark.sim
def test_bench_ablation_eo1_rows_at_ci_size(tmp_path, capsys):
    """Collect one Meta-World episode, train EO1 and EO1+Point two steps each on the demo recipe
    (the fine-tuned LLM runs every step: no feature cache), evaluate one short episode each."""
    pytest.importorskip("metaworld")
    from pointact.cli import bench

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["ablation", "--out", str(tmp_path), "--tasks", "reach", "--methods", "eo1,eo1_point",
                              "--episodes", "1", "--eval-episodes", "1", "--eval-max-steps", "8", "--steps", "2",
                              "--workers", "1", "--no-progress"])
    assert bench.run(args) == 0
    result = json.loads((tmp_path / "ablation.json").read_text())
    assert set(result["results"]) == {"eo1", "eo1_point"}
    for method in ("eo1", "eo1_point"):
        row = result["results"][method]
        # the row is the method's own evaluation, read back from its results.json; one task: mean = task
        evaluated = json.loads((tmp_path / method / "eval" / "results.json").read_text())
        assert row["reach"]["trials"] == 1 and row["reach"]["success_per_episode"] == (
            evaluated["tasks"]["reach"]["success_per_episode"])
        assert row["mean"]["rate"] == row["reach"]["rate"] == evaluated["mean_success"] == (
            sum(row["reach"]["success_per_episode"]) / 1)
        saved = json.loads((tmp_path / method / "train" / "train_config.json").read_text())
        assert saved["policy"]["policy_type"] == "eo1" and not saved["vlm_cache_dir"]
    assert not (tmp_path / "vlm_cache").exists() or not any((tmp_path / "vlm_cache").rglob("*.safetensors"))
    assert (tmp_path / "ablation.png").is_file() and "eo1_point" in capsys.readouterr().out
