"""EO1 / EO1+Point: flow matching inside the (tiny, offline, trainable) Qwen2.5-VL language model."""

import dataclasses

import numpy as np
import pytest
import torch
from safetensors import safe_open

from pointact.policy import EO1Config, load_policy, make_policy
from pointact.policy.base import VLM_PREFIX
from pointact.policy.normalize import compute_norm_stats
from pointact.vlm import VLMConfig, make_tiny_qwen25vl
from pointact.vlm.config import TinyQwenConfig

from ._synth import make_batch, select

# narrower than the default tiny build: EO1 trains the whole LLM, so every test step pays for it
TINY = TinyQwenConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
                      num_key_value_heads=2, vision_hidden_size=16, vision_intermediate_size=32, vision_depth=1,
                      vision_num_heads=2)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return str(make_tiny_qwen25vl(tmp_path_factory.mktemp("eo1_vlm") / "tiny-qwen2.5-vl", TINY))


def _cfg(tiny_dir, use_points=False, use_images=True, **kw):
    vlm = VLMConfig(tiny_dir=tiny_dir, tiny=TINY, dtype="float32", image_size=56, freeze=False,
                    use_images=use_images, system_prompt=None)
    return EO1Config.tiny(vlm=vlm, use_points=use_points, state_dim=3, action_dim=2, **kw)


def _batch(cfg, counts=(50, 30), seed=0):
    b = make_batch(list(counts), state_dim=3, action_dim=2, chunk=cfg.chunk_size, seed=seed)
    del b["vlm_tokens"], b["vlm_mask"]
    rng = np.random.default_rng(seed)
    b["images"] = [[rng.integers(0, 255, (56, 56, 3), dtype=np.uint8)] for _ in counts]
    words = ["pick up the red block", "open the drawer", "push", "close the top drawer of the cabinet"]
    b["instruction"] = [words[i % len(words)] for i in range(len(counts))]
    return b


def _select(batch, idx):
    out = select(batch, idx)
    out["images"] = [batch["images"][i] for i in idx]
    return out


def test_config_validation_messages(tiny_dir):
    with pytest.raises(ValueError, match=r"vlm\.freeze=False"):
        EO1Config.tiny(vlm=VLMConfig(model_path="tiny", freeze=True))
    with pytest.raises(ValueError, match="action_attention"):
        _cfg(tiny_dir, action_attention="full")
    with pytest.raises(ValueError, match="vlm_token_dim"):
        _cfg(tiny_dir, vlm_token_dim=16)
    assert _cfg(tiny_dir, use_points=True).ptv3.enc_mode  # the decoder is never built


def test_prefix_attention_is_the_llms_own_causal_attention(tiny_dir):
    """For one unpadded sample the hand-built mask equals transformers' default causal mask."""
    cfg = _cfg(tiny_dir, use_points=True)
    policy = make_policy(cfg).eval()
    with torch.no_grad():
        ctx = policy.build_context(_batch(cfg, counts=(40,)))
        prefix = policy.build_prefix(ctx)
        assert prefix.valid.all()
        ours = policy._run_lm(prefix.embeds, policy._prefix_rows(prefix.valid), prefix.position_ids)
        theirs = policy.lm(inputs_embeds=prefix.embeds, position_ids=prefix.position_ids).last_hidden_state
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("use_points", [False, True], ids=["eo1", "eo1_point"])
@pytest.mark.parametrize("attention", ["causal", "bidirectional"])
def test_prefix_kv_cache_gives_the_actions_of_recomputing_the_prefix(tiny_dir, use_points, attention):
    cfg = _cfg(tiny_dir, use_points=use_points, action_attention=attention, num_inference_steps=3)
    policy = make_policy(cfg).eval()
    batch = _batch(cfg, counts=(50, 20, 35))
    noise = torch.randn(3, cfg.chunk_size, cfg.action_dim, generator=torch.Generator().manual_seed(1))
    cached = policy.sample_actions(batch, noise)
    recomputed = policy.sample_actions(batch, noise, reuse_prefix_cache=False)
    assert (cached - recomputed).abs().max() <= 1e-5
    assert (cached - noise).abs().max() > 1e-2  # the flow moved the noise


def test_action_attention_pattern_changes_what_early_action_tokens_see(tiny_dir):
    causal = make_policy(_cfg(tiny_dir)).eval()
    bidir = make_policy(_cfg(tiny_dir, action_attention="bidirectional")).eval()
    bidir.load_state_dict(causal.state_dict())
    batch = _batch(causal.config)
    x = torch.randn(2, causal.config.chunk_size, 2)
    tau = torch.full((2,), 0.3)
    with torch.no_grad():
        pc, pb = causal.build_prefix(causal.build_context(batch)), bidir.build_prefix(bidir.build_context(batch))
        vc, vb = causal.velocity_full(pc, x, tau), bidir.velocity_full(pb, x, tau)
        x2 = x.clone()
        x2[:, -1] += 1.0  # perturb the last action token only
        vc2 = causal.velocity_full(pc, x2, tau)
    torch.testing.assert_close(vc[:, :-1], vc2[:, :-1])  # causal: earlier tokens never see later ones
    assert (vc[:, -1] - vc2[:, -1]).abs().max() > 1e-4
    assert (vc[:, 0] - vb[:, 0]).abs().max() > 1e-4  # bidirectional: the first token sees the chunk


def test_batch_invariance_with_clouds_of_different_sizes(tiny_dir):
    cfg = _cfg(tiny_dir, use_points=True)
    policy = make_policy(cfg).eval()
    batch = _batch(cfg, counts=(60, 23, 150, 9))
    full = policy.predict_action_chunk(batch)
    for i in range(4):
        alone = policy.predict_action_chunk(_select(batch, [i]))
        torch.testing.assert_close(full[i : i + 1], alone, atol=1e-5, rtol=1e-5)
    # the points do reach the actions
    moved = dict(batch, coord=batch["coord"] + 0.05, feat=torch.cat([batch["feat"][:, :3] + 0.05, batch["feat"][:, 3:]], 1))
    assert (policy.predict_action_chunk(moved) - full).abs().max() > 1e-4


def test_gradients_reach_the_llm_and_the_point_projector_not_the_vision_tower(tiny_dir):
    policy = make_policy(_cfg(tiny_dir, use_points=True))
    visual = list(policy.vlm_backbone.model.visual.parameters())
    assert visual and not any(p.requires_grad for p in visual)
    loss, metrics = policy(_batch(policy.config))
    loss.backward()
    assert set(metrics) == {"flow_mse", "loss"} and torch.isfinite(loss)
    assert all(p.grad is None for p in visual)
    named = dict(policy.named_parameters())
    for name in ("vlm_backbone.model.language_model.layers.0.self_attn.q_proj.weight",
                 "vlm_backbone.model.language_model.layers.1.mlp.down_proj.weight",
                 "vlm_backbone.model.language_model.embed_tokens.weight",
                 "io.point_proj.1.weight", "io.point_encoder.embedding.stem.linear.weight",
                 "io.state_proj.weight", "io.action_in.weight", "io.action_out.weight"):
        grad = named[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    trainable = {n for n, p in named.items() if p.requires_grad}
    missing = sorted(n for n in trainable if named[n].grad is None)
    assert not missing, missing[:5]
    # trainable = the LLM + what EO1 adds (the frozen vision tower is not counted)
    n_lm = sum(p.numel() for p in policy.lm.parameters())
    assert policy.num_parameters() == n_lm + sum(p.numel() for p in policy.io.parameters())


def test_images_reach_the_actions_through_the_frozen_vision_tower(tiny_dir):
    policy = make_policy(_cfg(tiny_dir)).eval()
    b1 = _batch(policy.config)
    b2 = dict(b1, images=[[np.zeros((56, 56, 3), np.uint8)], [np.full((56, 56, 3), 255, np.uint8)]])
    assert (policy.predict_action_chunk(b1) - policy.predict_action_chunk(b2)).abs().max() > 1e-5


def test_cached_vlm_tokens_are_refused(tiny_dir):
    policy = make_policy(_cfg(tiny_dir))
    batch = dict(_batch(policy.config), vlm_tokens=torch.zeros(2, 3, 32), vlm_mask=torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="unset vlm_cache_dir"):
        policy(batch)


def test_flow_loss_decreases_on_fixed_flow_times(tiny_dir):
    """With τ and ε fixed (reseeded each step) the loss is a deterministic function of the weights."""
    torch.manual_seed(0)
    policy = make_policy(_cfg(tiny_dir, use_images=False))
    batch = _batch(policy.config)
    opt = torch.optim.Adam(policy.trainable_parameters(), lr=3e-3)
    losses = []
    for _ in range(12):
        torch.manual_seed(0)
        loss, metrics = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["loss"])
    assert losses[-1] < losses[0] / 3, losses


def test_overfits_a_noise_chunk_pair_and_the_sampler_reconstructs_the_chunk(tiny_dir):
    """Trained on one (noise, chunk) pair at the sampler's flow times 0, 1/4, 2/4, 3/4, the Euler sampler
    started from that noise (through the prefix KV cache) lands on the chunk: training and sampling
    agree on the flow's time convention, direction and step size."""
    cfg = _cfg(tiny_dir, use_images=False, num_inference_steps=4)
    torch.manual_seed(0)
    policy = make_policy(cfg)
    batch = _batch(cfg, counts=(40,))
    valid = torch.ones(1, cfg.chunk_size, dtype=torch.bool)
    noise = torch.randn(1, cfg.chunk_size, 2, generator=torch.Generator().manual_seed(5))
    steps = 120
    opt = torch.optim.Adam(policy.trainable_parameters(), lr=5e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1 - i / steps)
    losses = []
    for step in range(steps):
        loss, metrics = policy.flow_loss(policy.build_context(batch), batch["action"], valid,
                                         tau=torch.full((1,), (step % 4) / 4), noise=noise)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(metrics["flow_mse"].item())
    assert losses[-1] < losses[0] / 20, losses
    policy.eval()
    err = (policy.sample_actions(batch, noise) - batch["action"]).abs()[valid]
    assert err.max() < 0.15, err  # unit-variance targets (identity stats: normalised = robot units)


@pytest.mark.parametrize("use_points", [False, True], ids=["eo1", "eo1_point"])
def test_save_load_round_trip(tiny_dir, tmp_path, use_points):
    cfg = _cfg(tiny_dir, use_points=use_points)
    policy = make_policy(cfg)
    batch = _batch(cfg)
    policy.set_norm_stats({"state": compute_norm_stats(batch["state"].numpy() * 2 + 1),
                           "action": compute_norm_stats(batch["action"].numpy().reshape(-1, 2))})
    opt = torch.optim.SGD(policy.trainable_parameters(), lr=0.1)
    loss, _ = policy(batch)
    loss.backward()
    opt.step()  # the LLM now differs from the tiny build: it must travel with the checkpoint
    policy.eval()
    ref = policy.predict_action_chunk(batch)
    policy.save_pretrained(tmp_path / "ckpt")
    with safe_open(str(tmp_path / "ckpt" / "model.safetensors"), "pt") as f:
        assert any(k.startswith(VLM_PREFIX + "model.language_model.") for k in f.keys())  # noqa: SIM118
    loaded = load_policy(tmp_path / "ckpt")
    assert type(loaded).__name__ == "EO1Policy" and loaded.config == cfg
    torch.testing.assert_close(loaded.predict_action_chunk(batch), ref, atol=1e-6, rtol=1e-5)
    fresh = make_policy(cfg).eval()
    assert (fresh.predict_action_chunk(batch) - ref).abs().max() > 1e-6


def test_parameter_counts_at_the_3b_width():
    """EO1 trains the Qwen2.5-VL-3B language model plus its projections; EO1+Point adds PTv3-L's encoder."""
    from transformers import Qwen2_5_VLModel

    from pointact.policy.eo1.modeling_eo1 import EO1Projections, qwen25vl_3b_hf_config
    from pointact.ptv3 import PTv3Config

    def count(module):
        return sum(p.numel() for p in module.parameters())

    shared = {"vlm": VLMConfig(freeze=False), "state_dim": 8, "action_dim": 7, "chunk_size": 16, "n_action_steps": 8}
    with torch.device("meta"):
        vlm = Qwen2_5_VLModel(qwen25vl_3b_hf_config())
        eo1 = EO1Projections(EO1Config(**shared), 2048)
        eo1_point = EO1Projections(EO1Config(use_points=True, ptv3=PTv3Config.large(in_channels=6), **shared), 2048)
        encoder_only = count(eo1_point.point_encoder)
    n_lm, n_vit = count(vlm.language_model), count(vlm.visual)
    # 36 x (q 2048^2+b, k/v 2048*256+b, o 2048^2, MLP 3*2048*11008, 2 RMSNorms) + embeddings 151936*2048 + final norm
    assert n_lm == 36 * (2 * 2048**2 + 2048 + 2 * (2048 * 256 + 256) + 3 * 2048 * 11008 + 2 * 2048) + 151936 * 2048 + 2048
    assert 3.74e9 < n_lm + n_vit < 3.76e9  # Qwen2.5-VL-3B: 3.75B with its frozen vision tower
    d, s, a = 2048, 8, 7
    assert count(eo1) == (s * d + d) + (a * d + d) + (2 * d * d + d) + (d * d + d) + (d * a + a)
    assert count(eo1_point) - count(eo1) == encoder_only + 2 * 768 + (768 * d + d) + (d * d + d)
    print(f"EO1 trainable {(n_lm + count(eo1)) / 1e9:.4f}B = LLM {n_lm} + projections {count(eo1)}; "
          f"EO1+Point {(n_lm + count(eo1_point)) / 1e9:.4f}B (+ PTv3-L encoder {encoder_only}); frozen ViT {n_vit}")


def test_gradient_checkpointing_gives_the_same_gradients(tiny_dir):
    plain = make_policy(_cfg(tiny_dir))
    ckpt = make_policy(_cfg(tiny_dir, gradient_checkpointing=True))
    ckpt.load_state_dict(plain.state_dict())
    assert ckpt.lm.gradient_checkpointing and not plain.lm.gradient_checkpointing
    batch = _batch(plain.config)
    for policy in (plain, ckpt):
        torch.manual_seed(0)
        loss, _ = policy(batch)
        loss.backward()
    grads = {n: p.grad for n, p in plain.named_parameters() if p.grad is not None}
    for n, p in ckpt.named_parameters():
        if n in grads:
            torch.testing.assert_close(p.grad, grads[n], atol=1e-6, rtol=1e-4)


def test_bf16_autocast_inference_is_close_to_float32(tiny_dir):
    policy = make_policy(_cfg(tiny_dir, use_points=True)).eval()
    batch = _batch(policy.config)
    ref = policy.predict_action_chunk(batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = policy.predict_action_chunk(batch)
    assert low.dtype == torch.float32 and torch.isfinite(low).all()
    assert (low - ref).abs().max() < 0.1 * ref.abs().max() + 0.05


def test_eager_attention_gives_the_sdpa_actions(tiny_dir):
    """The hand-built mask in both formats: boolean for SDPA, additive float for eager attention."""
    sdpa = make_policy(_cfg(tiny_dir, use_points=True)).eval()
    cfg = _cfg(tiny_dir, use_points=True)
    eager_cfg = EO1Config.tiny(vlm=dataclasses.replace(cfg.vlm, attn_implementation="eager"), use_points=True,
                               state_dim=3, action_dim=2)
    eager = make_policy(eager_cfg).eval()
    eager.load_state_dict(sdpa.state_dict())
    batch = _batch(cfg, counts=(40, 12, 25))
    torch.testing.assert_close(eager.predict_action_chunk(batch), sdpa.predict_action_chunk(batch),
                               atol=1e-5, rtol=1e-5)
