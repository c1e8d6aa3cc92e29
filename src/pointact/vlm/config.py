"""Torch-free configuration of the frozen Qwen2.5-VL backbone and of the offline tiny build."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pointact.config_io import JsonConfig, as_config

__all__ = ["DEFAULT_SYSTEM_PROMPT", "TinyQwenConfig", "VLMConfig"]

#: The system turn the Qwen2.5-VL chat template inserts when none is given.
DEFAULT_SYSTEM_PROMPT = "You are a helpful assistant."

_DTYPES = ("bfloat16", "float32")


@dataclass(frozen=True)
class TinyQwenConfig(JsonConfig):
    """Size knobs of the offline tiny Qwen2.5-VL (random weights, real Qwen tokenizer).

    The vocabulary is the real one (151 936 rows), so `hidden_size` dominates the file size:
    64 channels give a ~40 MB float32 checkpoint that builds in a few seconds.
    """

    hidden_size: int = 64
    intermediate_size: int = 128
    num_hidden_layers: int = 4
    num_attention_heads: int = 4
    num_key_value_heads: int = 2
    vision_hidden_size: int = 32
    vision_intermediate_size: int = 64
    vision_depth: int = 2
    vision_num_heads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        for name in (
            "hidden_size",
            "intermediate_size",
            "num_hidden_layers",
            "num_attention_heads",
            "num_key_value_heads",
            "vision_hidden_size",
            "vision_intermediate_size",
            "vision_depth",
            "vision_num_heads",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"TinyQwenConfig.{name} must be a positive int, got {value!r}")
        if self.hidden_size % self.num_attention_heads:
            raise ValueError(
                f"TinyQwenConfig.hidden_size ({self.hidden_size}) must be divisible by num_attention_heads "
                f"({self.num_attention_heads}); change one of them"
            )
        head_dim = self.hidden_size // self.num_attention_heads
        if head_dim % 2 or head_dim < 6:
            raise ValueError(
                f"TinyQwenConfig head dim hidden_size/num_attention_heads = {head_dim} must be even and >= 6 "
                "(the 3-D rotary embedding splits it into temporal/height/width sections)"
            )
        if self.num_attention_heads % self.num_key_value_heads:
            raise ValueError(
                f"TinyQwenConfig.num_attention_heads ({self.num_attention_heads}) must be a multiple of "
                f"num_key_value_heads ({self.num_key_value_heads})"
            )
        if (
            self.vision_hidden_size % self.vision_num_heads
            or (self.vision_hidden_size // self.vision_num_heads) % 2
        ):
            raise ValueError(
                f"TinyQwenConfig.vision_hidden_size ({self.vision_hidden_size}) / vision_num_heads "
                f"({self.vision_num_heads}) must be an even integer"
            )


@dataclass
class VLMConfig(JsonConfig):
    """Configuration of the frozen Qwen2.5-VL backbone (`pointact.vlm.build_vlm_backbone`).

    Attributes:
        model_path: ``"tiny"`` for the offline tiny build (random weights, real tokenizer; built on
            demand in `tiny_dir` or ``~/.cache/pointact/tiny-qwen2.5-vl``), or a local directory of
            Qwen2.5-VL weights (config.json, model*.safetensors, tokenizer files,
            preprocessor_config.json). Nothing is ever downloaded.
        select_layer: use the hidden states after this many LLM decoder layers (0 = the input
            embeddings); the layers above are dropped from memory. ``None`` = the full model and its
            final RMSNorm, the same as ``select_layer = num_hidden_layers``.
        dtype: weights and compute dtype, ``"bfloat16"`` (default) or ``"float32"``.
        image_size: every view is resized to ``image_size x image_size`` (snapped to a multiple of
            patch_size * merge_size = 28: 256 -> 252 px -> 18 x 18 patches -> 81 tokens per view).
        use_images: ``False`` encodes the instruction only (the paper's no-image ablation).
        freeze: ``True`` (default) = requires_grad False, eval mode and ``no_grad`` encoding;
            ``False`` = the unfrozen-VLM ablation, gradients flow through `encode`.
        max_text_tokens: instructions are truncated to this many tokens.
        system_prompt: the chat template's system turn; ``None`` drops the system turn.
        tiny_dir: where the tiny build lives (only for ``model_path == "tiny"``); ``None`` = the
            user cache.
        tiny: size knobs of the tiny build.
        attn_implementation: transformers attention backend (``"sdpa"`` or ``"eager"``).
    """

    model_path: str = "tiny"
    select_layer: int | None = None
    dtype: Literal["bfloat16", "float32"] = "bfloat16"
    image_size: int = 256
    use_images: bool = True
    freeze: bool = True
    max_text_tokens: int = 64
    system_prompt: str | None = DEFAULT_SYSTEM_PROMPT
    tiny_dir: str | None = None
    tiny: TinyQwenConfig = field(default_factory=TinyQwenConfig)
    attn_implementation: Literal["sdpa", "eager"] = "sdpa"

    def __post_init__(self) -> None:
        self.tiny = as_config(TinyQwenConfig, self.tiny, "vlm.tiny")
        if not isinstance(self.model_path, str) or not self.model_path:
            raise ValueError(
                f"vlm.model_path must be 'tiny' or a local Qwen2.5-VL directory, got {self.model_path!r}"
            )
        if self.select_layer is not None and (
            isinstance(self.select_layer, bool)
            or not isinstance(self.select_layer, int)
            or self.select_layer < 0
        ):
            raise ValueError(
                f"vlm.select_layer must be None or an int >= 0 (number of LLM layers kept), got {self.select_layer!r}"
            )
        for name in ("use_images", "freeze"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"vlm.{name} must be True or False, got {getattr(self, name)!r}")
        if self.system_prompt is not None and not isinstance(self.system_prompt, str):
            raise ValueError(f"vlm.system_prompt must be a string or None, got {self.system_prompt!r}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"vlm.dtype must be one of {_DTYPES}, got {self.dtype!r}")
        if not isinstance(self.image_size, int) or self.image_size < 28:
            raise ValueError(
                f"vlm.image_size must be an int >= 28 (the vision patch x merge size), got {self.image_size!r}"
            )
        if not isinstance(self.max_text_tokens, int) or self.max_text_tokens < 1:
            raise ValueError(f"vlm.max_text_tokens must be an int >= 1, got {self.max_text_tokens!r}")
        if self.attn_implementation not in ("sdpa", "eager"):
            raise ValueError(
                f"vlm.attn_implementation must be 'sdpa' or 'eager', got {self.attn_implementation!r}"
            )
        if self.tiny_dir is not None and self.model_path != "tiny":
            raise ValueError(
                f"vlm.tiny_dir is only used with model_path='tiny', got model_path={self.model_path!r}; "
                "unset tiny_dir"
            )

    @property
    def is_tiny(self) -> bool:
        return self.model_path == "tiny"

