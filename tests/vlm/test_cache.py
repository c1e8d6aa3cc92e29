"""VLMFeatureCache: hits equal recomputation, misses fill it, other backbones never read it."""

from __future__ import annotations

import json

import pytest
import torch

from pointact.vlm import VLMFeatureCache
from pointact.vlm.cache import frame_key

TEXTS = ["pick up the red block", "open the drawer", "push the button"]


@pytest.fixture
def frames(random_views):
    return [
        random_views(20, [(64, 64)]),
        random_views(21, [(64, 64), (48, 80)]),
        random_views(22, [(32, 32)]),
    ], TEXTS


def test_miss_then_hit_returns_identical_tensors(tmp_path, backbone, frames):
    images, texts = frames
    cache = VLMFeatureCache(tmp_path / "vlm_cache", backbone)
    first, first_mask = cache.encode(images, texts)
    assert (cache.hits, cache.misses) == (0, 3)
    direct, direct_mask = backbone.encode(images, texts)
    assert torch.equal(first_mask, direct_mask)
    torch.testing.assert_close(first, direct, atol=2e-5, rtol=1e-4)
    assert len(list(cache.dir.glob("*/*.safetensors"))) == 3

    reopened = VLMFeatureCache(tmp_path / "vlm_cache", backbone)
    second, second_mask = reopened.encode(images, texts)
    assert (reopened.hits, reopened.misses) == (3, 0)
    assert torch.equal(second, first) and torch.equal(second_mask, first_mask)


def test_partial_hits_are_merged_in_order(tmp_path, backbone, frames):
    images, texts = frames
    cache = VLMFeatureCache(tmp_path, backbone)
    cache.encode(images[1:2], texts[1:2])
    tokens, mask = cache.encode(images, texts)
    assert (cache.hits, cache.misses) == (1, 3)
    alone, alone_mask = backbone.encode(images[2:], texts[2:])
    n = int(alone_mask.sum())
    torch.testing.assert_close(tokens[2, :n], alone[0, :n], atol=2e-5, rtol=1e-4)
    assert int(mask[2].sum()) == n and torch.all(tokens[2, n:] == 0)


def test_other_backbone_never_reads_it(tmp_path, backbone, make_backbone, frames):
    images, texts = frames
    VLMFeatureCache(tmp_path, backbone).encode(images, texts)
    layer2 = make_backbone(select_layer=2)
    other = VLMFeatureCache(tmp_path, layer2)
    assert other.dir != VLMFeatureCache(tmp_path, backbone).dir
    tokens, _ = other.encode(images, texts)
    assert (other.hits, other.misses) == (0, 3)
    expected, _ = layer2.encode(images, texts)
    torch.testing.assert_close(tokens, expected, atol=2e-5, rtol=1e-4)


def test_tampered_namespace_is_refused(tmp_path, backbone):
    cache = VLMFeatureCache(tmp_path, backbone)
    ident = cache.dir / "identity.json"
    record = json.loads(ident.read_text())
    record["identity"] = "0" * 64
    ident.write_text(json.dumps(record))
    with pytest.raises(ValueError, match="another backbone"):
        VLMFeatureCache(tmp_path, backbone)


def test_unfrozen_backbone_refused(tmp_path, make_backbone):
    with pytest.raises(ValueError, match="frozen"):
        VLMFeatureCache(tmp_path, make_backbone(freeze=False))


def test_corrupt_entry_is_recomputed(tmp_path, backbone, frames):
    images, texts = frames
    cache = VLMFeatureCache(tmp_path, backbone)
    good, _ = cache.encode(images[:1], texts[:1])
    cache.path_for(cache.key(images[0], texts[0])).write_bytes(b"not a safetensors file")
    again, _ = cache.encode(images[:1], texts[:1])
    assert cache.misses == 2
    torch.testing.assert_close(again, good)


def test_wrong_shape_entry_is_recomputed(tmp_path, backbone, frames):
    from safetensors.torch import save_file

    images, texts = frames
    cache = VLMFeatureCache(tmp_path, backbone)
    good, _ = cache.encode(images[:1], texts[:1])
    save_file({"tokens": torch.zeros(5, 7)}, cache.path_for(cache.key(images[0], texts[0])))
    again, _ = cache.encode(images[:1], texts[:1])
    assert cache.misses == 2
    torch.testing.assert_close(again, good)


def test_frame_key_depends_on_content(random_views):
    a = random_views(0, [(16, 16)])
    b = [a[0].copy()]
    assert frame_key(a, "x") == frame_key(b, "x")
    b[0][0, 0, 0] ^= 1
    assert frame_key(a, "x") != frame_key(b, "x")
    assert frame_key(a, "x") != frame_key(a, "y")
    assert frame_key(a, "x") != frame_key([a[0].reshape(8, 32, 3)], "x")


def test_text_only_backbone_keys_ignore_images(tmp_path, make_backbone, random_views):
    cache = VLMFeatureCache(tmp_path, make_backbone(use_images=False))
    cache.encode([random_views(0, [(16, 16)])], ["x"])
    cache.encode([random_views(1, [(16, 16)])], ["x"])
    assert (cache.hits, cache.misses) == (1, 1)
