"""``benchmarks/paper_scale.py`` at full width and reduced depth: a random-weight Qwen2.5-VL directory of
the 3B's shapes (2 LLM layers, 2 ViT blocks) written shard by shard, loaded through ``from_pretrained``,
PointACT-L trained one step, run, saved, loaded and served, and the GPU plan computed from it."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("paper_scale", REPO / "benchmarks" / "paper_scale.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_published_3b_configuration_and_the_gpu_arithmetic():
    bench = _bench()
    cfg = bench.qwen25_vl_3b_config()
    text, vision = cfg.text_config, cfg.vision_config
    assert (text.hidden_size, text.num_hidden_layers, text.num_attention_heads, text.num_key_value_heads,
            text.intermediate_size, text.vocab_size) == (2048, 36, 16, 2, 11008, 151936)
    assert (vision.depth, vision.hidden_size, vision.out_hidden_size, vision.num_heads) == (32, 1280, 2048, 16)
    full = bench.full_qwen25_vl_3b_backbone_bytes()
    assert 3.6e9 < full / 2 < 3.9e9  # Qwen2.5-VL-3B: ~3.75B parameters without the tied LM head
    plan = bench.gpu_plan(300_000_000, full, 2 * 1024**3)  # 2 GiB of activations a sample
    fixed_gib = full / 1024**3 + 16 * 3e8 / 1024**3 + plan["reserve_gib"]
    assert plan["max_micro_batch"] == int((80 - fixed_gib) // 2)
    assert plan["micro_batch"] * plan["grad_accum_steps"] == 64 and plan["micro_batch"] <= plan["max_micro_batch"]
    assert bench.gpu_plan(300_000_000, full, 0.1 * 1024**3)["grad_accum_steps"] == 1


@pytest.mark.slow
@pytest.mark.timeout(1800)  # minutes on a shared 2-core CPU: one PointACT-L step at full VLM width
def test_full_width_reduced_depth_runs_end_to_end(tmp_path):
    bench = _bench()
    out = tmp_path / "paper_scale"
    assert bench.main(["--out", str(out), "--llm-layers", "2", "--vit-depth", "2", "--points", "1024",
                       "--autocast", "fp32", "--repeats", "1"]) == 0
    result = json.loads((out / "paper_scale.json").read_text())
    index = json.loads((out / "qwen2_5_vl_3b_random" / "model.safetensors.index.json").read_text())
    assert any(k.endswith("embed_tokens.weight") for k in index["weight_map"]) and result["model_dir"]["shards"] >= 1
    model = result["model"]
    assert 3.0e8 < model["trainable_params"] < 3.3e8  # PointACT-L
    assert result["input"]["vlm_tokens"][-1] == 2048 and result["input"]["points"] <= 1024
    assert result["input"]["chunk"] == [1, 16, 7] and result["serve"]["actions_shape"] == [16, 7]
    for step in ("vlm_feature_extraction", "expert_train_step", "inference_vlm_plus_expert", "checkpoint_save",
                 "checkpoint_load", "serve_one_request"):
        assert result["steps"][step]["seconds"] > 0 and result["steps"][step]["peak_rss_mib"] > 0
    assert result["activations"]["per_sample_bytes"] > 0
    plan = result["gpu_plan_h100_80gb"]
    assert plan["micro_batch"] * plan["grad_accum_steps"] == 64
    rates = result["inference_rate"]
    assert set(rates) == {"vlm_plus_expert", "expert_vlm_tokens_reused"}
    assert all(r["repeats"] == 1 and r["hz"] > 0 for r in rates.values())
    table = bench.markdown(result)  # what benchmarks/gpu_check.sh prints
    for step in result["steps"]:
        assert bench.STEP_LABELS[step] in table
    assert "tokens reused" in table and f"grad_accum_steps {plan['grad_accum_steps']}" in table


def test_a_cuda_run_without_a_gpu_says_so(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is visible")
    with pytest.raises(SystemExit, match=r"torch\.cuda\.is_available\(\) is False; use --device cpu"):
        _bench().main(["--out", str(tmp_path / "ps"), "--device", "cuda"])
    assert not (tmp_path / "ps").exists()
