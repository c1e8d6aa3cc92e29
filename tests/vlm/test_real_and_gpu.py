"""Checks that need what CI lacks: real Qwen2.5-VL weights (slow) or a CUDA device (gpu)."""

from __future__ import annotations

import os

import pytest
import torch

from pointact.vlm import VLMConfig, VLMFeatureCache, build_vlm_backbone

REAL_DIR = os.environ.get("POINTACT_QWEN25VL_DIR")


@pytest.mark.slow
@pytest.mark.skipif(
    not REAL_DIR, reason="set POINTACT_QWEN25VL_DIR to a local Qwen2.5-VL-3B-Instruct directory"
)
def test_real_qwen25vl_3b(random_views):
    backbone = build_vlm_backbone(VLMConfig(model_path=REAL_DIR, dtype="bfloat16", select_layer=12))
    assert backbone.hidden_size == 2048 and backbone.tokens_per_view == 81
    assert len(backbone.model.language_model.layers) == 12
    images = [random_views(0, [(480, 640)]), random_views(1, [(256, 256), (256, 256)])]
    texts = ["pick up the red block", "open the top drawer"]
    tokens, mask = backbone.encode(images, texts)
    assert torch.isfinite(tokens[mask]).all()
    single, single_mask = backbone.encode(images[:1], texts[:1])
    n = int(single_mask.sum())
    rel = (tokens[0, :n] - single[0, :n]).norm() / single[0, :n].norm()
    assert rel < 2e-2


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(make_backbone, tiny_dir, random_views, tmp_path):
    cpu = make_backbone()
    gpu = build_vlm_backbone(VLMConfig(tiny_dir=str(tiny_dir), dtype="float32")).to("cuda")
    images, texts = [random_views(0, [(256, 256)]), random_views(1, [(64, 64)] * 2)], ["a b", "c d e"]
    tokens, mask = gpu.encode(images, texts)
    assert tokens.device.type == "cuda" and mask.device.type == "cuda"
    expected, expected_mask = cpu.encode(images, texts)
    assert torch.equal(mask.cpu(), expected_mask)
    torch.testing.assert_close(tokens.cpu(), expected, atol=1e-3, rtol=1e-3)
    cached, _ = VLMFeatureCache(tmp_path, gpu).encode(images, texts)
    torch.testing.assert_close(cached, tokens.cpu())
    bf16 = build_vlm_backbone(VLMConfig(tiny_dir=str(tiny_dir), dtype="bfloat16")).to("cuda")
    low, _ = bf16.encode(images, texts)
    assert ((low - tokens)[mask].norm() / tokens[mask].norm()) < 0.05
