"""The optimised policy code computes what the code before the CPU performance work computed.

``fixtures/reference_outputs.safetensors`` was written by ``fixtures/make_reference.py`` at commit
fcfd180 (before the optimisations); every case is rerun here in float32 and must agree within 1e-5:
eval predictions, the expert's final action tokens and point features, the training loss,
per-parameter gradient projections (train mode: order shuffling, gradients through every path)
and the set of parameters without a gradient. One entry is newer: ``pointact_classification/predict``
was rewritten at the change of the keypose decode to one anchor point for all three axes (commit
7ff16d7, a deliberate change of what the head outputs: only its x, y, z moved); that case's tokens,
point features, loss and gradients are still fcfd180's.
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
        if key == "grad_is_none":
            assert torch.equal(got[key], ref), f"{name}: another set of parameters gets no gradient"
            continue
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
def test_bf16_inference_weight_cache_matches_plain_autocast(name):
    """The cached bf16 inference weights give exactly what autocast over the float32 weights gives,
    are rebuilt when the weights change, and never replace the float32 parameters."""
    policy, batch = build(name)
    policy.eval()

    def predict(cache: bool) -> torch.Tensor:
        policy.low_precision_weight_cache = cache
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return policy.predict_action_chunk(batch)

    slow = predict(False)
    assert policy._low_precision_weights() is None  # outside autocast: no cache
    fast = predict(True)
    torch.testing.assert_close(fast, slow, atol=0, rtol=0)
    torch.testing.assert_close(predict(True), fast, atol=0, rtol=0)  # reused
    ref32 = policy.predict_action_chunk(batch)
    assert 0 < (fast - ref32).abs().max() < 0.1 * max(1.0, float(ref32.abs().max()))  # really ran in bf16
    assert all(p.dtype == torch.float32 for p in policy.parameters())
    with torch.no_grad():  # an optimiser-like in-place update invalidates the copy
        for p in policy.parameters():
            if p.dim() == 2:
                p.mul_(1.5)
    torch.testing.assert_close(predict(True), predict(False), atol=0, rtol=0)
    assert not torch.equal(predict(True), fast)
    policy.train()
    assert "_low_precision_cache" not in policy.__dict__


def test_sparse_conv_pair_path_matches_the_gather_gemm():
    """The per-offset pair path of ``pointact.ptv3.submconv3d`` (float32/64 on sparse clouds, added by
    the CPU performance work) equals the single gather-GEMM, and its autograd gradients are right."""
    from pointact.ptv3 import neighbor_table, submconv3d
    from pointact.ptv3.sparse_conv import _neighbor_pairs, _SubMConv3dFunction

    gen = torch.Generator().manual_seed(0)
    cells = torch.randperm(12**3, generator=gen)[:150]
    grid = torch.stack([cells // 144, (cells // 12) % 12, cells % 12], -1)
    batch = (torch.arange(150) >= 90).long()
    nbr = neighbor_table(grid, batch)
    assert _neighbor_pairs(nbr).sparse  # sparse enough: the pair path runs
    feat = torch.randn(150, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(4, 3, 3, 3, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(4, generator=gen, dtype=torch.float64, requires_grad=True)
    dense = _SubMConv3dFunction.apply(feat, weight.reshape(4, 27, 5), nbr) + bias
    torch.testing.assert_close(submconv3d(feat, weight, nbr, bias), dense, atol=1e-12, rtol=1e-12)
    assert torch.autograd.gradcheck(lambda f, w, b: submconv3d(f, w, nbr, b), (feat, weight, bias))
