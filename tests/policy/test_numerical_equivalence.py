"""The optimised policy code computes what the code before the CPU performance work computed.

``fixtures/reference_outputs.safetensors`` was written by ``fixtures/make_reference.py`` at commit
fcfd180 (before the optimisations); every case is rerun here in float32 and must agree within 1e-5:
eval predictions, the expert's final action tokens and point features, the training loss and
per-parameter gradient projections (train mode: order shuffling, gradients through every path).
"""

from pathlib import Path

import pytest
import torch

from .reference_cases import CASES, build, run_case

FIXTURE = Path(__file__).parent / "fixtures" / "reference_outputs.safetensors"


@pytest.fixture(scope="module")
def reference() -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(FIXTURE))


@pytest.mark.parametrize("name", sorted(CASES))
def test_matches_the_pre_optimisation_reference(name, reference):
    got = run_case(name)
    keys = sorted(k.split("/", 1)[1] for k in reference if k.startswith(name + "/"))
    assert keys and sorted(got) == keys
    for key in keys:
        ref = reference[f"{name}/{key}"]
        assert torch.isfinite(ref).all() and ref.abs().max() > 0
        scale = max(1.0, float(ref.abs().max()))
        torch.testing.assert_close(got[key], ref, atol=1e-5 * scale, rtol=1e-5, msg=lambda m, k=key: f"{name}/{k}: {m}")


def test_reference_is_sensitive_to_the_weights(reference):
    """A tiny weight change must move the pinned outputs (the comparison above can fail)."""
    policy, batch = build("pointact_regression")
    with torch.no_grad():
        policy.expert.enc.enc1.block0.attn.qkv.weight.add_(1e-3)
    pred = policy.eval().predict_action_chunk(batch)
    assert (pred - reference["pointact_regression/predict"]).abs().max() > 1e-5


@pytest.mark.parametrize("name", ["pointact_regression", "pointact_classification", "gr00t_point"])
def test_bf16_inference_matches_plain_autocast(name):
    """The cached bf16 inference weights give what autocast over float32 weights gives."""
    policy, batch = build(name)
    policy.eval()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        fast = policy.predict_action_chunk(batch)
        again = policy.predict_action_chunk(batch)  # the cache is reused
    slow = policy.predict_action_chunk(batch, bf16_weight_cache=False) if _has_switch(policy) else None
    torch.testing.assert_close(fast, again, atol=0, rtol=0)
    ref32 = policy.predict_action_chunk(batch)
    assert (fast - ref32).abs().max() < 0.1 * max(1.0, float(ref32.abs().max()))
    if slow is not None:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            slow = policy.predict_action_chunk(batch, bf16_weight_cache=False)
        torch.testing.assert_close(fast, slow, atol=2e-2, rtol=2e-2)
    for p in policy.parameters():
        assert p.dtype == torch.float32  # the float32 master weights are untouched


def _has_switch(policy) -> bool:
    import inspect

    return "bf16_weight_cache" in inspect.signature(policy.predict_action_chunk).parameters
