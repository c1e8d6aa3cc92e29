"""Frozen Qwen2.5-VL backbone through transformers, the offline tiny build, and the feature cache.

``VLMConfig`` is torch-free; the torch/transformers parts load on first use::

    from pointact.vlm import VLMConfig, build_vlm_backbone
    backbone = build_vlm_backbone(VLMConfig())  # tiny build, RANDOM weights (tests / CPU demo)
    tokens, mask = backbone.encode([[rgb_uint8_hw3]], ["pick up the red block"])
"""

from __future__ import annotations

from pointact.registry import lazy_exports
from pointact.vlm.config import DEFAULT_SYSTEM_PROMPT, TinyQwenConfig, VLMConfig

__all__ = [
    "DEFAULT_SYSTEM_PROMPT",
    "TinyQwenConfig",
    "VLMBackbone",
    "VLMConfig",
    "VLMFeatureCache",
    "build_vlm_backbone",
    "default_tiny_dir",
    "ensure_tiny_qwen25vl",
    "make_tiny_qwen25vl",
]

_LAZY = {
    "VLMBackbone": "pointact.vlm.backbone",
    "build_vlm_backbone": "pointact.vlm.backbone",
    "VLMFeatureCache": "pointact.vlm.cache",
    "default_tiny_dir": "pointact.vlm.tiny",
    "ensure_tiny_qwen25vl": "pointact.vlm.tiny",
    "make_tiny_qwen25vl": "pointact.vlm.tiny",
}

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)
