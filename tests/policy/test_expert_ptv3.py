"""The PointACT expert is the PTv3 network: with its action branch off it computes what
``PointTransformerV3`` computes on the same weights, and every PTv3 option means the same in both."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from pointact.policy import PointACTConfig
from pointact.policy._tiny import tiny_ptv3_config
from pointact.policy.pointact.modeling_pointact import PointACTExpert
from pointact.ptv3 import Point, PointTransformerV3

from ._synth import TOKEN_DIM, make_cloud
from .reference_cases import set_weights

# patch 16 on clouds of 60 / 23 / 150 points: several windows, a padded window, overlapping tails
COUNTS = (60, 23, 150)
OPTIONS = dict(drop_path=0.3, layer_scale=0.7, qk_scale=0.2, upcast_softmax=True, mask_token=True,
               depth_mode="batch_global", attn_drop=0.0, proj_drop=0.0)


def _expert_and_ptv3(**ptv3_options) -> tuple[PointACTExpert, PointTransformerV3]:
    ptv3 = replace(tiny_ptv3_config(), **ptv3_options)
    cfg = PointACTConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, state_dim=3, action_dim=2, ptv3=ptv3)
    expert = PointACTExpert(cfg)
    set_weights(expert)
    plain = PointTransformerV3(ptv3)
    own = expert.state_dict()
    assert set(plain.state_dict()) <= set(own), "the expert lacks PTv3 keys"
    plain.load_state_dict({k: own[k] for k in plain.state_dict()}, strict=True)
    return expert, plain


def _point() -> Point:
    gen = torch.Generator().manual_seed(5)
    coord = torch.cat([make_cloud(n, gen) for n in COUNTS])
    feat = torch.cat([coord, torch.rand(coord.shape[0], 3, generator=gen)], 1)
    return Point.from_batch(coord, feat, torch.cumsum(torch.tensor(COUNTS), 0), 0.01)


@pytest.mark.parametrize("options", [{}, OPTIONS], ids=["defaults", "options"])
@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
def test_expert_with_action_branch_off_equals_the_ptv3_unet_in_eval(options, grad):
    expert, plain = _expert_and_ptv3(**options)
    expert.eval(), plain.eval()
    point = _point()
    with torch.set_grad_enabled(grad):
        got, ref = expert.forward_points(point), plain(point)
    assert got.feat.shape == (sum(COUNTS), plain.out_channels) and ref.feat.abs().max() > 0.1
    torch.testing.assert_close(got.feat, ref.feat, atol=1e-6, rtol=1e-6)
    # the comparison can fail: a changed point-path weight moves the expert
    with torch.no_grad():
        expert.dec.dec0.block0.attn.proj.weight.add_(1e-3)
        assert (expert.forward_points(point).feat - ref.feat).abs().max() > 1e-5


def test_expert_with_action_branch_off_equals_the_ptv3_unet_in_training():
    """Train mode, same seed: the same orders are shuffled and the same rows dropped (drop-path 0.3
    in every encoder and decoder block), and the gradients of the shared parameters agree."""
    expert, plain = _expert_and_ptv3(**OPTIONS, shuffle_orders=True)
    expert.train(), plain.train()
    point = _point()
    outs = []
    for model, run in ((expert, expert.forward_points), (plain, plain)):
        torch.manual_seed(7)
        feat = run(point).feat
        feat.square().mean().backward()
        outs.append((feat.detach(), {n: p.grad for n, p in model.named_parameters()}))
    (got, got_grad), (ref, ref_grad) = outs
    torch.testing.assert_close(got, ref, atol=1e-6, rtol=1e-6)
    for name, g in ref_grad.items():
        if g is None:  # the mask token: no masked points
            assert got_grad[name] is None, name
            continue
        torch.testing.assert_close(got_grad[name], g, atol=1e-6, rtol=1e-5, msg=lambda m, n=name: f"{n}: {m}")
    # drop-path really dropped rows: eval differs
    with torch.no_grad():
        assert (plain.eval()(point).feat - ref).abs().max() > 1e-3


def test_ptv3_options_mean_the_same_in_the_expert():
    expert, plain = _expert_and_ptv3(**OPTIONS)
    plain_mods = dict(plain.named_modules())
    blocks = [n for n in plain_mods if n.endswith(("block0", "block1"))]
    assert any(n.startswith("dec.") for n in blocks)
    for name in blocks:
        mine, ref = expert.get_submodule(name), plain_mods[name]
        assert mine.drop_path.p == ref.drop_path.p  # decoder blocks included
        assert mine.attn.upcast_attention and ref.attn.upcast_attention  # upcast_softmax
        assert mine.attn.scale == ref.attn.scale == 0.2
    assert max(expert.get_submodule(n).drop_path.p for n in blocks if n.startswith("dec.")) > 0
    assert expert.embedding.mask_token is not None  # mask_token builds the token (release keys load)


def test_freeze_encoder_freezes_the_ptv3_encoder_and_leaves_the_action_branch_trainable():
    expert, plain = _expert_and_ptv3(freeze_encoder=True)
    frozen = {n for n, p in expert.named_parameters() if not p.requires_grad}
    assert frozen == {n for n, p in plain.named_parameters() if not p.requires_grad}
    assert frozen and all(n.startswith(("embedding.", "enc.")) for n in frozen)
    trainable = {n for n, p in expert.named_parameters() if p.requires_grad}
    assert any(".down_a." in n for n in trainable) and any(".mlp_a." in n and n.startswith("enc.") for n in trainable)
    assert any(".cross." in n and n.startswith("enc.") for n in trainable)
    assert any(n.startswith("dec.") and ".attn." in n for n in trainable)


@pytest.mark.parametrize(("option", "message"), [("pre_norm", "pre_norm=True"), ("enc_mode", "enc_mode=False")])
def test_options_the_expert_cannot_honour_raise(option, message):
    ptv3 = replace(tiny_ptv3_config(), **{option: option == "enc_mode"})
    with pytest.raises(ValueError, match=message):
        PointACTExpert(PointACTConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, ptv3=ptv3))


@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
def test_expert_outputs_do_not_depend_on_the_query_trim(grad, monkeypatch):
    """The tail windows' trimmed queries (``PatchLayout.query_trim``) change no output of the whole
    expert (points, action tokens, VLM cross-attention): bit for bit without autograd, and the
    gradients to float rounding."""
    import pointact.ptv3.structure as structure

    ptv3 = tiny_ptv3_config(patch_size=16)
    cfg = PointACTConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, state_dim=3, action_dim=2, ptv3=ptv3)
    expert = PointACTExpert(cfg).eval()
    set_weights(expert)
    gen = torch.Generator().manual_seed(3)
    counts = (150, 9, 40)  # tails writing 6 and 8 of 16 slots at stage 0
    coord = torch.cat([make_cloud(n, gen) for n in counts])
    feat = torch.cat([coord, torch.rand(coord.shape[0], 3, generator=gen)], 1)
    offset = torch.cumsum(torch.tensor(counts), 0)
    state, ctx = torch.randn(3, 3, generator=gen), torch.randn(3, 5, cfg.vlm_proj_dim, generator=gen)
    ctx_mask = torch.ones(3, 5, dtype=torch.bool)
    monkeypatch.setattr(structure, "QUERY_TRIM_MIN_PAIRS", 0)  # trim these small windows too
    runs = []
    for min_saving in (structure.QUERY_TRIM_MIN_SAVING, 2.0):  # 2.0: never trim
        monkeypatch.setattr(structure, "QUERY_TRIM_MIN_SAVING", min_saving)
        expert.zero_grad(set_to_none=True)
        with torch.set_grad_enabled(grad):
            point, z_a = expert(coord, feat, offset, state, ctx, ctx_mask)
            if grad:
                (point.feat.square().mean() + z_a.square().mean()).backward()
        layouts = [v for k, v in point.cache.items() if k[0] == "patch"]  # the output stage's (stage 0)
        assert layouts and all((lay.query_trim is not None) == (min_saving < 1) for lay in layouts)
        runs.append((point.feat.detach(), z_a.detach(), {n: p.grad for n, p in expert.named_parameters()}))
    (feat_t, z_t, grad_t), (feat_u, z_u, grad_u) = runs
    assert z_t.abs().max() > 0.1
    if grad:
        torch.testing.assert_close(feat_t, feat_u, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(z_t, z_u, atol=1e-6, rtol=1e-6)
        for name, g in grad_u.items():
            if g is not None:
                torch.testing.assert_close(grad_t[name], g, atol=1e-6, rtol=1e-5, msg=lambda m, n=name: f"{n}: {m}")
    else:
        assert torch.equal(feat_t, feat_u) and torch.equal(z_t, z_u)
