"""Our torchvision-free preprocessing against transformers' own image processor and tokenizer."""

from __future__ import annotations

import numpy as np
import pytest
from transformers import Qwen2VLImageProcessorPil

from pointact.vlm.preprocess import ImageParams, preprocess_views, snap_image_size


@pytest.fixture(scope="module")
def hf_processor(tiny_dir):
    return Qwen2VLImageProcessorPil.from_pretrained(tiny_dir, local_files_only=True)


@pytest.mark.parametrize("side_in", [256, 252, 250])
def test_pixels_match_transformers_processor(hf_processor, tiny_dir, random_views, side_in):
    views = random_views(side_in, [(side_in, side_in)] * 3)
    ref = hf_processor(images=views, return_tensors="np")
    ours, grid = preprocess_views(views, snap_image_size(side_in, 28), ImageParams.from_dir(tiny_dir))
    np.testing.assert_array_equal(grid, ref["image_grid_thw"])
    assert ours.dtype == np.float32 and ours.shape == ref["pixel_values"].shape
    np.testing.assert_allclose(ours, ref["pixel_values"], rtol=0, atol=2e-6)


def test_snap_and_tokens_per_view(backbone):
    assert snap_image_size(256, 28) == 252
    assert snap_image_size(224, 28) == 224
    assert snap_image_size(10, 28) == 28
    assert backbone.side == 252 and backbone.tokens_per_view == 81


def test_non_square_views_are_resized_to_square(tiny_dir, random_views):
    pixel_values, grid = preprocess_views(
        random_views(0, [(120, 160), (480, 640)]), 252, ImageParams.from_dir(tiny_dir)
    )
    assert grid.tolist() == [[1, 18, 18], [1, 18, 18]]
    assert pixel_values.shape == (2 * 18 * 18, 3 * 2 * 14 * 14)


def test_prompt_ids_equal_tokenized_chat_text(backbone, random_views):
    """Our id assembly equals tokenizing the chat-template text with expanded image pads."""
    instruction = "put the mug on the plate, then close the drawer"
    inputs = backbone._prepare([random_views(1, [(64, 64), (64, 64)])], [instruction])
    pads = "<|image_pad|>" * 81
    text = (
        "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\n"
        + f"<|vision_start|>{pads}<|vision_end|>" * 2
        + f"{instruction}<|im_end|>\n<|im_start|>assistant\n"
    )
    expected = backbone.tokenizer(text, add_special_tokens=False)["input_ids"]
    assert inputs["input_ids"][0].tolist() == expected
    assert inputs["mm_token_type_ids"][0].tolist() == [int(i == 151655) for i in expected]
    assert inputs["pixel_values"].shape == (2 * 324, 1176)


def test_instruction_truncated_to_max_text_tokens(make_backbone):
    short = make_backbone(max_text_tokens=3, use_images=False)
    full = make_backbone(use_images=False)
    text = "one two three four five six seven"
    n_short = int(short._prepare(None, [text])["attention_mask"].sum())
    n_full = int(full._prepare(None, [text])["attention_mask"].sum())
    n_text = len(full.tokenizer(text, add_special_tokens=False)["input_ids"])
    assert n_full - n_short == n_text - 3
