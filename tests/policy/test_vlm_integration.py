"""PointACT with the real (tiny, offline) Qwen2.5-VL backbone: frozen by default, the unfrozen
and the no-image ablations, and checkpoints that do not duplicate a frozen VLM."""

import numpy as np
import pytest
import torch
from safetensors import safe_open

from pointact.policy import PointACTConfig, load_policy, make_policy
from pointact.policy.base import VLM_PREFIX
from pointact.vlm import VLMConfig, make_tiny_qwen25vl

from ._synth import make_batch


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return str(make_tiny_qwen25vl(tmp_path_factory.mktemp("policy_vlm") / "tiny-qwen2.5-vl"))


def _cfg(tiny_dir, **vlm_kw):
    vlm = VLMConfig(tiny_dir=tiny_dir, dtype="float32", image_size=56, **vlm_kw)
    return PointACTConfig.tiny(vlm=vlm, state_dim=3, action_dim=2)


def _batch(cfg, seed=0, with_tokens=False):
    b = make_batch([50, 30], state_dim=3, action_dim=2, chunk=cfg.chunk_size, seed=seed)
    rng = np.random.default_rng(seed)
    b["images"] = [[rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)] for _ in range(2)]
    b["instruction"] = ["pick up the red block", "open the drawer"]
    if not with_tokens:
        del b["vlm_tokens"], b["vlm_mask"]
    return b


def test_frozen_vlm_gets_no_gradient_and_is_not_saved(tiny_dir, tmp_path):
    cfg = _cfg(tiny_dir)
    policy = make_policy(cfg)
    vlm_params = list(policy.vlm_backbone.parameters())
    assert vlm_params and not any(p.requires_grad for p in vlm_params)
    batch = _batch(cfg)
    loss, _ = policy(batch)
    loss.backward()
    assert all(p.grad is None for p in vlm_params)
    assert policy.vlm_proj[1].weight.grad is not None and policy.vlm_proj[1].weight.grad.abs().sum() > 0
    policy.eval()
    ref = policy.predict_action_chunk(batch)
    policy.save_pretrained(tmp_path / "ckpt")
    with safe_open(str(tmp_path / "ckpt" / "model.safetensors"), "pt") as f:
        keys = list(f.keys())
    assert keys and not any(k.startswith(VLM_PREFIX) for k in keys)
    assert policy.num_parameters() < sum(p.numel() for p in vlm_params)  # the expert is small next to the VLM
    loaded = load_policy(tmp_path / "ckpt")  # rebuilds the VLM from config.vlm
    torch.testing.assert_close(loaded.predict_action_chunk(batch), ref, atol=1e-6, rtol=1e-5)


def test_unfrozen_vlm_ablation_trains_and_saves_the_vlm(tiny_dir, tmp_path):
    cfg = _cfg(tiny_dir, freeze=False)
    policy = make_policy(cfg)
    loss, _ = policy(_batch(cfg))
    loss.backward()
    grads = [p.grad for p in policy.vlm_backbone.parameters() if p.requires_grad]
    assert grads and any(g is not None and g.abs().sum() > 0 for g in grads)
    policy.save_pretrained(tmp_path / "ckpt")
    with safe_open(str(tmp_path / "ckpt" / "model.safetensors"), "pt") as f:
        assert any(k.startswith(VLM_PREFIX) for k in f.keys())  # noqa: SIM118


def test_no_image_ablation_ignores_images(tiny_dir):
    cfg = _cfg(tiny_dir, use_images=False)
    policy = make_policy(cfg).eval()
    b1 = _batch(cfg)
    b2 = dict(b1, images=[[np.zeros((64, 64, 3), np.uint8)], [np.full((64, 64, 3), 255, np.uint8)]])
    torch.testing.assert_close(policy.predict_action_chunk(b1), policy.predict_action_chunk(b2))
    with_images = make_policy(_cfg(tiny_dir)).eval()
    out1 = with_images.predict_action_chunk(b1)
    out2 = with_images.predict_action_chunk(b2)
    assert not torch.allclose(out1, out2)  # images do reach the policy when enabled


def test_the_policy_reads_its_training_features_through_an_attached_cache(tiny_dir, tmp_path):
    """``attach_vlm_feature_cache``: the training loss is the same with and without the cache (first call fills
    it, the second reads it: no new entries), prediction leaves it alone, a trained VLM refuses it."""
    cfg = _cfg(tiny_dir)
    torch.manual_seed(0)
    policy = make_policy(cfg)
    batch = _batch(cfg)
    torch.manual_seed(1)
    plain, plain_metrics = policy(batch)
    policy.attach_vlm_feature_cache(tmp_path / "cache")
    entries = lambda: sorted(p.name for p in (tmp_path / "cache").rglob("*.safetensors"))  # noqa: E731
    for _ in range(2):  # miss (encoded, stored), then hit (read back)
        torch.manual_seed(1)
        cached, cached_metrics = policy(batch)
        torch.testing.assert_close(cached, plain, rtol=1e-6, atol=1e-6)
        assert cached_metrics.keys() == plain_metrics.keys()
        assert len(entries()) == 2 and "vlm_tokens" not in batch  # one per frame; the caller's batch is untouched
    cache = policy._vlm_feature_cache
    assert (cache.misses, cache.hits) == (2, 2)
    policy.eval().predict_action_chunk(batch)
    assert (cache.misses, cache.hits) == (2, 2)
    with pytest.raises(ValueError, match=r"frozen VLM backbone .*unset --vlm_cache_dir"):
        make_policy(_cfg(tiny_dir, freeze=False)).attach_vlm_feature_cache(tmp_path / "other")
