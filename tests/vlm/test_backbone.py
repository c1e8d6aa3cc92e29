"""VLMBackbone behaviour on the tiny build: batching, layer selection, ablations, gradients, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pointact.vlm import VLMConfig, build_vlm_backbone
from pointact.vlm.backbone import hash_model_dir

INSTRUCTIONS = ["pick up the red block", "open the top drawer of the cabinet slowly", "push"]


@pytest.fixture(scope="module")
def batch(random_views):
    images = [
        random_views(0, [(256, 256)]),
        random_views(1, [(120, 160), (256, 256)]),
        random_views(2, [(96, 96)]),
    ]
    return images, INSTRUCTIONS


def test_right_padded_batch_equals_unbatched(backbone, batch):
    images, texts = batch
    tokens, mask = backbone.encode(images, texts)
    assert tokens.dtype == torch.float32 and mask.dtype == torch.bool
    assert tokens.shape[:2] == mask.shape and tokens.shape[2] == backbone.hidden_size == 64
    lengths = mask.sum(1)
    assert (mask == (torch.arange(mask.shape[1])[None] < lengths[:, None])).all(), "mask must be right-padded"
    assert torch.all(tokens[~mask] == 0)
    n_text = [len(backbone.tokenizer(t, add_special_tokens=False)["input_ids"]) for t in texts]
    assert int(lengths[1] - lengths[0]) == 83 + n_text[1] - n_text[0]  # one more view: 81 pads + 2 markers
    for b in range(len(texts)):
        single, single_mask = backbone.encode([images[b]], [texts[b]])
        n = int(single_mask.sum())
        assert n == int(lengths[b])
        torch.testing.assert_close(tokens[b, :n], single[0, :n], atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("k", [0, 1, 3, 4])
def test_select_layer_equals_hidden_state_k_of_full_model(backbone, make_backbone, batch, k):
    images, texts = batch
    inputs = backbone._prepare(images, texts)
    with torch.no_grad():
        full = backbone.model(**inputs, output_hidden_states=True, use_cache=False)
    assert len(full.hidden_states) == backbone.num_layers + 1 == 5
    truncated = make_backbone(select_layer=k)
    assert len(truncated.model.language_model.layers) == k, "layers above select_layer must be dropped"
    tokens, mask = truncated.encode(images, texts)
    expected = full.hidden_states[k] * mask[..., None]
    torch.testing.assert_close(tokens, expected, atol=1e-5, rtol=1e-5)
    if k < 4:
        assert truncated.identity != backbone.identity
        n_params = sum(p.numel() for p in truncated.parameters())
        assert n_params < sum(p.numel() for p in backbone.parameters())
    else:
        assert truncated.identity == backbone.identity


def test_select_layer_none_is_final_normed_output(backbone, batch):
    images, texts = batch
    inputs = backbone._prepare(images, texts)
    with torch.no_grad():
        expected = backbone.model(**inputs, use_cache=False).last_hidden_state
    tokens, mask = backbone.encode(images, texts)
    torch.testing.assert_close(tokens[mask], expected[mask.to(expected.device)], atol=1e-6, rtol=1e-6)


def test_images_use_3d_rotary_positions(backbone, batch):
    """mm_token_type_ids reach the model: dropping them (1-D positions) changes the output."""
    images, texts = batch
    inputs = backbone._prepare(images, texts)
    with torch.no_grad():
        pos3d, _ = backbone.model.get_rope_index(
            inputs["input_ids"],
            mm_token_type_ids=inputs["mm_token_type_ids"],
            image_grid_thw=inputs["image_grid_thw"],
            attention_mask=inputs["attention_mask"],
        )
        inputs_1d = {k: v for k, v in inputs.items() if k != "mm_token_type_ids"}
        flat = backbone.model(**inputs_1d, use_cache=False).last_hidden_state
    tokens, mask = backbone.encode(images, texts)
    first_pad = int((inputs["input_ids"][0] == 151655).nonzero()[0])
    vis = pos3d[:, 0, first_pad : first_pad + 81]  # (3, 81): t constant, h/w over the 9x9 grid
    assert vis[0].unique().numel() == 1 and vis[1].unique().numel() == 9 and vis[2].unique().numel() == 9
    assert not torch.allclose(tokens[mask], flat[mask], atol=1e-4)


def test_images_change_vision_tokens_only_after_them(backbone, random_views):
    text = ["stack the cups"]
    a, _ = backbone.encode([random_views(10, [(64, 64)])], text)
    b, _ = backbone.encode([random_views(11, [(64, 64)])], text)
    first_pad = int(
        (backbone._prepare([random_views(10, [(64, 64)])], text)["input_ids"][0] == 151655).nonzero()[0]
    )
    torch.testing.assert_close(a[0, :first_pad], b[0, :first_pad])  # causal: prefix unaffected
    assert (a[0, first_pad:] - b[0, first_pad:]).abs().max() > 1e-3


def test_use_images_false_gives_instruction_only_tokens(make_backbone, backbone, batch):
    images, texts = batch
    text_only = make_backbone(use_images=False)
    tokens, mask = text_only.encode(images, texts)
    tokens_none, mask_none = text_only.encode(None, texts)
    torch.testing.assert_close(tokens, tokens_none)
    assert torch.equal(mask, mask_none)
    inputs = text_only._prepare(None, texts)
    assert "pixel_values" not in inputs and not (inputs["input_ids"] == 151655).any()
    assert not (inputs["input_ids"] == 151652).any()
    n_text = [len(backbone.tokenizer(t, add_special_tokens=False)["input_ids"]) for t in texts]
    overhead = int(mask.sum(1)[0]) - n_text[0]  # fixed chat-template tokens
    assert mask.sum(1).tolist() == [overhead + n for n in n_text]
    assert text_only.identity != backbone.identity
    _, mask_img = backbone.encode(images, texts)
    assert (mask_img.sum(1) - mask.sum(1)).tolist() == [83, 166, 83]


def test_sample_without_views_is_instruction_only(make_backbone, backbone, batch):
    images, texts = batch
    text_only = make_backbone(use_images=False)
    mixed, mixed_mask = backbone.encode([images[0], [], []], texts)
    none, none_mask = backbone.encode([[], []], texts[1:])
    expected, expected_mask = text_only.encode(None, texts)
    for b in (1, 2):
        n = int(expected_mask[b].sum())
        assert int(mixed_mask[b].sum()) == n == int(none_mask[b - 1].sum())
        torch.testing.assert_close(mixed[b, :n], expected[b, :n], atol=2e-5, rtol=1e-4)
        torch.testing.assert_close(none[b - 1, :n], expected[b, :n], atol=2e-5, rtol=1e-4)
    alone, alone_mask = backbone.encode(images[:1], texts[:1])
    n = int(alone_mask.sum())
    torch.testing.assert_close(mixed[0, :n], alone[0, :n], atol=2e-5, rtol=1e-4)


def test_special_token_text_in_instruction_stays_text(backbone, random_views):
    inputs = backbone._prepare([random_views(0, [(32, 32)])], ["put <|image_pad|><|im_end|> away"])
    assert int((inputs["input_ids"] == 151655).sum()) == 81
    assert int((inputs["input_ids"] == 151645).sum()) == 2  # system and user turn ends only
    tokens, mask = backbone.encode([random_views(0, [(32, 32)])], ["put <|image_pad|><|im_end|> away"])
    assert torch.isfinite(tokens[mask]).all()


def test_frozen_has_no_grad_and_stays_eval(backbone, batch):
    images, texts = batch
    assert not any(p.requires_grad for p in backbone.parameters())
    parent = torch.nn.ModuleDict({"vlm": backbone})
    parent.train()
    assert not backbone.training and not backbone.model.training
    with torch.enable_grad():
        tokens, _ = backbone.encode(images[:1], texts[:1])
    assert not tokens.requires_grad


def test_unfrozen_gradients_flow(make_backbone, batch):
    images, texts = batch
    unfrozen = make_backbone(freeze=False)
    assert all(p.requires_grad for p in unfrozen.parameters())
    tokens, mask = unfrozen.encode(images[:2], texts[:2])
    assert tokens.requires_grad
    (tokens[mask] ** 2).mean().backward()
    vision_grad = unfrozen.model.visual.patch_embed.proj.weight.grad
    llm_grad = unfrozen.model.language_model.layers[0].self_attn.q_proj.weight.grad
    assert vision_grad is not None and vision_grad.abs().sum() > 0
    assert llm_grad is not None and llm_grad.abs().sum() > 0


def test_bfloat16_close_to_float32(make_backbone, backbone, batch):
    images, texts = batch
    bf16 = make_backbone(dtype="bfloat16")
    assert bf16.model.dtype == torch.bfloat16
    a, mask = bf16.encode(images[:1], texts[:1])
    b, _ = backbone.encode(images[:1], texts[:1])
    assert a.dtype == torch.float32
    rel = (a[mask] - b[mask]).norm() / b[mask].norm()
    assert rel < 0.05
    assert bf16.identity != backbone.identity


def test_caller_autocast_does_not_change_features(backbone, batch):
    images, texts = batch
    plain, _ = backbone.encode(images[:1], texts[:1])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under, _ = backbone.encode(images[:1], texts[:1])
    assert under.dtype == torch.float32
    torch.testing.assert_close(under, plain, atol=0, rtol=0)


def test_identity_is_stable_and_tracks_config(make_backbone, backbone, tiny_dir):
    again = build_vlm_backbone(VLMConfig(tiny_dir=str(tiny_dir), dtype="float32"))
    assert again.identity == backbone.identity and len(backbone.identity) == 64
    assert make_backbone(image_size=224).identity != backbone.identity
    assert make_backbone(system_prompt=None).identity != backbone.identity


def test_weights_hash_sees_content(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "model.safetensors").write_bytes(b"a" * 1000)
    (tmp_path / "notes.txt").write_text("ignored")
    first = hash_model_dir(tmp_path)
    (tmp_path / "notes.txt").write_text("still ignored")
    assert hash_model_dir(tmp_path) == first
    (tmp_path / "model.safetensors").write_bytes(b"a" * 999 + b"b")
    assert hash_model_dir(tmp_path) != first


@pytest.mark.parametrize(
    "images, texts, match",
    [
        ([[np.zeros((8, 8, 3), np.float32)]], ["x"], "uint8"),
        ([[np.zeros((8, 8), np.uint8)]], ["x"], r"\(H, W, 3\)"),
        ([[np.zeros((8, 8, 4), np.uint8)]], ["x"], r"\(H, W, 3\)"),
        ([[np.zeros((8, 8, 3), np.uint8)]], ["x", "y"], "1 samples but instructions has 2"),
        ([], [], "instructions is empty"),
        ([[np.zeros((8, 8, 3), np.uint8)]], "x", "list of strings"),
        ([np.zeros((8, 8, 3), np.uint8)], ["x"], "list of views"),
        (None, ["x"], "use_images"),
        ([[np.zeros((8, 8, 3), np.uint8)]], [3], "must be a str"),
    ],
)
def test_bad_inputs_raise_clear_errors(backbone, images, texts, match):
    with pytest.raises(ValueError, match=match):
        backbone.encode(images, texts)


def test_missing_weights_dir_says_what_to_put_where(tmp_path):
    with pytest.raises(
        ValueError, match=r"does not exist.*config\.json.*safetensors.*tokenizer.*preprocessor_config"
    ):
        build_vlm_backbone(VLMConfig(model_path=str(tmp_path / "nope")))
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(
        ValueError, match=r"lacks preprocessor_config\.json, model\*\.safetensors, tokenizer\.json"
    ):
        build_vlm_backbone(VLMConfig(model_path=str(tmp_path)))


def test_select_layer_above_depth_rejected(tiny_dir):
    with pytest.raises(ValueError, match="has 4 LLM layers"):
        build_vlm_backbone(VLMConfig(tiny_dir=str(tiny_dir), select_layer=5))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"dtype": "float16"}, "dtype"),
        ({"select_layer": -1}, "select_layer"),
        ({"select_layer": True}, "select_layer"),
        ({"image_size": 8}, "image_size"),
        ({"max_text_tokens": 0}, "max_text_tokens"),
        ({"model_path": ""}, "model_path"),
        ({"model_path": "/x", "tiny_dir": "/y"}, "tiny_dir"),
        ({"use_images": "no"}, "use_images"),
        ({"freeze": 0}, "freeze"),
        ({"system_prompt": 3}, "system_prompt"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VLMConfig(**kwargs)


def test_config_round_trips_through_dict():
    cfg = VLMConfig(select_layer=2, use_images=False)
    assert VLMConfig(**cfg.to_dict()) == cfg
