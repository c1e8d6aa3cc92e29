"""PTv3 checkpoint initialisation of the point path, and the S/B/L parameter counts."""

import logging

import pytest
import torch
from safetensors.torch import load_file

from pointact.policy import PointACTConfig, make_policy
from pointact.policy.pointact.modeling_pointact import PointACTPolicy
from pointact.ptv3 import PTv3Config

from ._synth import TOKEN_DIM, make_batch


def test_point_path_initialises_from_the_reference_ptv3_checkpoint(fixtures_dir, caplog):
    ckpt = fixtures_dir / "ptv3_reference"
    import json

    ptv3 = PTv3Config.from_dict(json.loads((ckpt / "config.json").read_text()), enc_mode=False,
                                dec_channels=(16, 32, 64, 128), dec_depths=(1, 1, 1, 1),
                                dec_num_head=(1, 2, 4, 8), dec_patch_size=(32, 32, 32, 32))
    pc = PointACTConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM).point_cloud
    from dataclasses import replace

    cfg = PointACTConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, ptv3=ptv3, state_dim=3, action_dim=2,
                              point_cloud=replace(pc, features="xyz_rgb_normal"), pretrained_ptv3_path=str(ckpt))
    with caplog.at_level(logging.INFO, logger="pointact.policy.base"):
        policy = make_policy(cfg)
    ref = load_file(str(ckpt / "model.safetensors"))
    report = policy.ptv3_load_report
    assert sorted(report["loaded"]) == sorted(ref)  # every reference tensor found its place
    assert report["unexpected"] == [] and report["wrong_shape"] == []
    own = policy.expert.state_dict()
    for k, v in ref.items():
        torch.testing.assert_close(own[k], v, atol=0, rtol=0)
    # what stays at init: the action branch, the cross-attention and the (absent) decoder
    assert any(".mlp_a." in k for k in report["missing"]) and any(k.startswith("dec.") for k in report["missing"])
    assert not any(k in ref for k in report["missing"])
    assert "loaded 128 tensors" in caplog.text
    # and the initialised policy runs on 9-channel clouds
    b = make_batch([40, 30], chunk=cfg.chunk_size)
    b["feat"] = torch.cat([b["feat"], torch.nn.functional.normalize(torch.randn(70, 3), dim=1)], 1)
    loss, _ = policy(b)
    assert torch.isfinite(loss)


@pytest.mark.parametrize(("size", "count", "paper_m"), [
    ("small", 58_706_087, 59), ("base", 164_921_575, 167), ("large", 310_606_791, 314),
])
def test_parameter_counts_match_the_paper(size, count, paper_m):
    """The README's 58.7M / 164.9M / 310.6M, exactly: a parameter count is deterministic, so any
    architecture change shows here. The paper's rounded figures are within 1.5%."""
    cfg = getattr(PointACTConfig, size)(vlm=None, vlm_token_dim=2048)  # Qwen2.5-VL-3B hidden size
    with torch.device("meta"):
        policy = PointACTPolicy(cfg)
    n = policy.num_parameters()
    assert n == count, f"PointACT-{size}: {n:,} parameters, the README states {count / 1e6:.1f}M ({count:,})"
    assert abs(n / 1e6 - paper_m) / paper_m < 0.015
