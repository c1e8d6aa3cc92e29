"""A checkpoint in the layout of the released Qwen2.5-VL-3B-Instruct (flat config.json, `model.layers.*` +
`visual.*` keys, sharded safetensors with an index) loads through the same path as the tiny build."""

from __future__ import annotations

import json
import logging
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from pointact.vlm import VLMConfig, build_vlm_backbone


def _hub_config(tiny_cfg: dict) -> dict:
    """config.json as shipped with Qwen2.5-VL-3B-Instruct, with the tiny sizes."""
    text, vision = tiny_cfg["text_config"], tiny_cfg["vision_config"]
    return {
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "attention_dropout": 0.0,
        "bos_token_id": 151643,
        "eos_token_id": 151645,
        "vision_start_token_id": 151652,
        "vision_end_token_id": 151653,
        "vision_token_id": 151654,
        "image_token_id": 151655,
        "video_token_id": 151656,
        "hidden_act": "silu",
        "hidden_size": text["hidden_size"],
        "initializer_range": 0.02,
        "intermediate_size": text["intermediate_size"],
        "max_position_embeddings": 128000,
        "max_window_layers": 70,
        "model_type": "qwen2_5_vl",
        "num_attention_heads": text["num_attention_heads"],
        "num_hidden_layers": text["num_hidden_layers"],
        "num_key_value_heads": text["num_key_value_heads"],
        "rms_norm_eps": 1e-06,
        "rope_theta": 1000000.0,
        "sliding_window": 32768,
        "tie_word_embeddings": True,
        "torch_dtype": "bfloat16",
        "transformers_version": "4.41.2",
        "use_cache": True,
        "use_sliding_window": False,
        "vision_config": {
            "depth": vision["depth"],
            "hidden_act": "silu",
            "hidden_size": vision["hidden_size"],
            "intermediate_size": vision["intermediate_size"],
            "num_heads": vision["num_heads"],
            "in_chans": 3,
            "out_hidden_size": vision["out_hidden_size"],
            "patch_size": 14,
            "spatial_merge_size": 2,
            "spatial_patch_size": 14,
            "window_size": 112,
            "fullatt_block_indexes": vision["fullatt_block_indexes"],
            "tokens_per_second": 2,
            "temporal_patch_size": 2,
        },
        "rope_scaling": {"type": "mrope", "mrope_section": text["rope_parameters"]["mrope_section"]},
        "vocab_size": text["vocab_size"],
    }


@pytest.fixture(scope="module")
def hub_dir(tiny_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("vlm_hub") / "Qwen2.5-VL-tiny"
    out.mkdir()
    for name in ("tokenizer.json", "tokenizer_config.json", "preprocessor_config.json"):
        shutil.copy(tiny_dir / name, out / name)
    state = load_file(tiny_dir / "model.safetensors")
    state = {
        k.replace("model.language_model.", "model.").replace("model.visual.", "visual."): v
        for k, v in state.items()
    }
    assert any(k.startswith("visual.") for k in state) and any(k.startswith("model.layers.") for k in state)
    keys = sorted(state)
    weight_map = {}
    for i, part in enumerate((keys[: len(keys) // 2], keys[len(keys) // 2 :])):
        name = f"model-0000{i + 1}-of-00002.safetensors"
        save_file({k: state[k].contiguous() for k in part}, out / name, metadata={"format": "pt"})
        weight_map.update(dict.fromkeys(part, name))
    (out / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    (out / "config.json").write_text(
        json.dumps(_hub_config(json.loads((tiny_dir / "config.json").read_text())))
    )
    return out


def test_hub_layout_loads_the_same_weights(hub_dir, backbone, random_views):
    hub = build_vlm_backbone(VLMConfig(model_path=str(hub_dir), dtype="float32"))
    images, texts = [random_views(5, [(100, 100)])], ["wipe the table"]
    expected, _ = backbone.encode(images, texts)
    tokens, _ = hub.encode(images, texts)
    torch.testing.assert_close(tokens, expected, atol=0, rtol=0)
    assert hub.identity != backbone.identity  # other files, other identity


def test_hub_layout_select_layer_skips_upper_layers_quietly(hub_dir, make_backbone, caplog):
    with caplog.at_level(logging.WARNING, logger="pointact.vlm"):
        hub = build_vlm_backbone(VLMConfig(model_path=str(hub_dir), dtype="float32", select_layer=2))
    assert len(hub.model.language_model.layers) == 2
    assert not [r for r in caplog.records if "not used" in r.getMessage()]
    layer2 = make_backbone(select_layer=2)
    a, _ = hub.encode([[]], ["x"])
    b, _ = layer2.encode([[]], ["x"])
    torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_missing_weights_refused(hub_dir, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(hub_dir, broken)
    index = json.loads((broken / "model.safetensors.index.json").read_text())
    shard = broken / "model-00001-of-00002.safetensors"
    state = load_file(shard)
    dropped = sorted(state)[0]
    del state[dropped]
    save_file(state, shard, metadata={"format": "pt"})
    del index["weight_map"][dropped]
    (broken / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(ValueError, match="lacks 1 weights"):
        build_vlm_backbone(VLMConfig(model_path=str(broken), dtype="float32"))
