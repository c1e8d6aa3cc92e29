"""The frozen Qwen2.5-VL backbone: transformers' model, our preprocessing, selectable layer."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pointact.vlm.config import VLMConfig
from pointact.vlm.preprocess import (
    ImageParams,
    build_prompt_ids,
    preprocess_views,
    snap_image_size,
    tokens_per_view,
    validate_inputs,
)
from pointact.vlm.tiny import TINY_MARKER_FILE, ensure_tiny_qwen25vl

__all__ = ["VLMBackbone", "build_vlm_backbone", "check_model_dir", "hash_model_dir"]

logger = logging.getLogger(__name__)

_IDENTITY_FORMAT = 1
_SPECIAL = (
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|endoftext|>",
)
_QWEN25_IDS = {
    "<|endoftext|>": 151643,
    "<|im_start|>": 151644,
    "<|im_end|>": 151645,
    "<|vision_start|>": 151652,
    "<|vision_end|>": 151653,
    "<|image_pad|>": 151655,
}
_HASH_FULL_LIMIT = 256 * 2**20  # files up to 256 MiB are hashed whole
_HASH_CHUNK = 4 * 2**20
_HASH_CACHE: dict[tuple[str, int, int], str] = {}
_TOKENIZER_CACHE: dict[tuple[str, tuple[int, ...]], object] = {}


def check_model_dir(path: str | os.PathLike) -> Path:
    """Return `path` if it looks like a local Qwen2.5-VL checkpoint, else raise ValueError saying what is missing."""
    model_dir = Path(path).expanduser()
    layout = (
        "a local Qwen2.5-VL checkpoint directory needs config.json, model.safetensors or "
        "model-*.safetensors (+ model.safetensors.index.json), tokenizer files (tokenizer.json or "
        "vocab.json + merges.txt, tokenizer_config.json) and preprocessor_config.json, e.g. a copy of "
        "Qwen/Qwen2.5-VL-3B-Instruct; or set vlm.model_path='tiny' for the offline tiny build"
    )
    if not model_dir.is_dir():
        raise ValueError(f"VLM weights directory {model_dir} does not exist: {layout}")
    missing = [
        name for name in ("config.json", "preprocessor_config.json") if not (model_dir / name).is_file()
    ]
    if not list(model_dir.glob("*.safetensors")):
        missing.append("model*.safetensors")
    if not (model_dir / "tokenizer.json").is_file() and not (
        (model_dir / "vocab.json").is_file() and (model_dir / "merges.txt").is_file()
    ):
        missing.append("tokenizer.json (or vocab.json + merges.txt)")
    if missing:
        raise ValueError(f"VLM weights directory {model_dir} lacks {', '.join(missing)}: {layout}")
    return model_dir


def _hash_file(path: Path) -> str:
    stat = path.stat()
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key in _HASH_CACHE:
        return _HASH_CACHE[key]
    digest = hashlib.sha256()
    digest.update(str(stat.st_size).encode())
    with path.open("rb") as f:
        if stat.st_size <= _HASH_FULL_LIMIT:
            for block in iter(lambda: f.read(_HASH_CHUNK), b""):
                digest.update(block)
        else:  # header + start/middle/end samples: seconds instead of minutes for a 7 GB checkpoint
            for offset in (0, stat.st_size // 2, max(0, stat.st_size - _HASH_CHUNK)):
                f.seek(offset)
                digest.update(f.read(_HASH_CHUNK))
    _HASH_CACHE[key] = digest.hexdigest()
    return _HASH_CACHE[key]


def hash_model_dir(model_dir: Path) -> str:
    """sha256 over the checkpoint's config, weights, tokenizer and preprocessor files.

    Weight files up to 256 MiB are hashed whole; larger shards by size + three 4 MiB samples
    (start, which holds the safetensors header, middle and end).
    """
    names = sorted(
        p.name
        for p in model_dir.iterdir()
        if p.is_file()
        and (
            p.suffix == ".safetensors"
            or p.name
            in (
                "config.json",
                "preprocessor_config.json",
                "tokenizer.json",
                "vocab.json",
                "merges.txt",
                "tokenizer_config.json",
            )
        )
    )
    digest = hashlib.sha256()
    for name in names:
        digest.update(name.encode())
        digest.update(_hash_file(model_dir / name).encode())
    return digest.hexdigest()


def _load_tokenizer(model_dir: Path):
    """``AutoTokenizer.from_pretrained`` memoised per directory and file versions (parsing takes seconds).

    Backbones only call the tokenizer, never modify it, so sharing one instance is safe.
    """
    from transformers import AutoTokenizer

    files = sorted(
        p for p in model_dir.iterdir() if p.name.startswith(("tokenizer", "vocab", "merges", "special"))
    )
    key = (str(model_dir.resolve()), tuple(p.stat().st_mtime_ns for p in files))
    if key not in _TOKENIZER_CACHE:
        _TOKENIZER_CACHE[key] = AutoTokenizer.from_pretrained(model_dir, local_files_only=True)
    return _TOKENIZER_CACHE[key]


def _torch_dtype(name: str) -> torch.dtype:
    return {"bfloat16": torch.bfloat16, "float32": torch.float32}[name]


class VLMBackbone(nn.Module):
    """Qwen2.5-VL base model (no lm_head) that turns camera views + instructions into tokens.

    Build it with `build_vlm_backbone`. Frozen by default (``cfg.freeze``): parameters have
    requires_grad False, the module stays in eval mode and `encode` runs under ``no_grad``.
    """

    def __init__(
        self, cfg: VLMConfig, model: nn.Module, tokenizer, image_params: ImageParams, weights_hash: str
    ):
        super().__init__()
        self.cfg = cfg
        self.model = model
        self.tokenizer = tokenizer
        self.image_params = image_params
        self.weights_hash = weights_hash
        self.num_layers = len(model.language_model.layers)
        self.side = snap_image_size(cfg.image_size, image_params.patch_size * image_params.merge_size)
        self.tokens_per_view = tokens_per_view(self.side, image_params)
        self.special_ids = {name: tokenizer.convert_tokens_to_ids(name) for name in _SPECIAL}
        mismatch = {k: v for k, v in self.special_ids.items() if v != _QWEN25_IDS[k]}
        if mismatch:
            raise ValueError(
                f"tokenizer special ids {mismatch} differ from Qwen2.5's {_QWEN25_IDS}; wrong tokenizer files"
            )
        if model.config.image_token_id != self.special_ids["<|image_pad|>"]:
            raise ValueError(
                f"config.json image_token_id {model.config.image_token_id} != tokenizer <|image_pad|> "
                f"{self.special_ids['<|image_pad|>']}; tokenizer and weights come from different checkpoints"
            )

        def _ids(text: str) -> list[int]:
            return list(tokenizer(text, add_special_tokens=False)["input_ids"])

        self._system_ids = _ids("system\n" + cfg.system_prompt) if cfg.system_prompt is not None else []
        self._newline_ids = _ids("\n")
        self._user_ids = _ids("user\n")
        self._assistant_ids = _ids("assistant\n")
        if cfg.freeze:
            self.requires_grad_(False)
            self.eval()

    def train(self, mode: bool = True) -> VLMBackbone:
        """A frozen backbone stays in eval mode whatever its parent module asks."""
        return super().train(mode and not self.cfg.freeze)

    @property
    def hidden_size(self) -> int:
        """D, the width of the returned tokens (2048 for Qwen2.5-VL-3B)."""
        return int(self.model.config.text_config.hidden_size)

    @property
    def identity(self) -> str:
        """sha256 hex of everything that determines `encode`'s output (for feature caches)."""
        return hashlib.sha256(json.dumps(self.identity_dict, sort_keys=True).encode()).hexdigest()

    @property
    def identity_dict(self) -> dict:
        """The fields hashed into `identity`: weights hash, layer, dtype, image size, prompt."""
        return {
            "format": _IDENTITY_FORMAT,
            "weights_sha256": self.weights_hash,
            "select_layer": self.num_layers,
            "final_norm": not isinstance(self.model.language_model.norm, nn.Identity),
            "dtype": self.cfg.dtype,
            "image_side_px": self.side,
            "use_images": self.cfg.use_images,
            "max_text_tokens": self.cfg.max_text_tokens,
            "system_prompt": self.cfg.system_prompt,
        }

    @property
    def device(self) -> torch.device:
        return self.model.get_input_embeddings().weight.device

    def _prepare(self, images, instructions: Sequence[str]) -> dict[str, torch.Tensor]:
        validate_inputs(images, instructions, self.cfg.use_images)
        text_ids = [
            ids[: self.cfg.max_text_tokens]
            # special-token text inside an instruction stays plain text (no injected image pads)
            for ids in self.tokenizer(
                list(instructions), add_special_tokens=False, split_special_tokens=True
            )["input_ids"]
        ]
        views_per_sample = [len(v) for v in images] if self.cfg.use_images else [0] * len(instructions)
        seqs = build_prompt_ids(
            text_ids,
            views_per_sample,
            self.tokens_per_view,
            self.special_ids,
            self._system_ids,
            self._newline_ids,
            self._user_ids,
            self._assistant_ids,
        )
        lengths = torch.tensor([len(s) for s in seqs])
        length = int(lengths.max())
        input_ids = torch.full((len(seqs), length), self.special_ids["<|endoftext|>"], dtype=torch.long)
        flat = torch.tensor([i for s in seqs for i in s], dtype=torch.long)
        attention_mask = torch.arange(length)[None, :] < lengths[:, None]  # (B, L) right-padded
        input_ids[attention_mask] = flat
        device = self.device
        inputs = {
            "input_ids": input_ids.to(device),
            "attention_mask": attention_mask.long().to(device),
        }
        if self.cfg.use_images and sum(views_per_sample) > 0:
            pixel_values, grid_thw = preprocess_views(
                [v for views in images for v in views], self.side, self.image_params
            )
            inputs["pixel_values"] = torch.from_numpy(pixel_values).to(device=device, dtype=self.model.dtype)
            inputs["image_grid_thw"] = torch.from_numpy(grid_thw).to(device)
            inputs["mm_token_type_ids"] = (input_ids == self.special_ids["<|image_pad|>"]).int().to(device)
        return inputs

    def prepare_inputs(self, images, instructions: Sequence[str]) -> dict[str, torch.Tensor]:
        """The model inputs `encode` feeds Qwen2.5-VL, for callers that run the model themselves.

        ``input_ids`` / ``attention_mask`` (B, L) right-padded chat prompts; with images also
        ``pixel_values``, ``image_grid_thw`` (V, 3) and ``mm_token_type_ids`` (B, L), on the backbone's device.
        """
        return self._prepare(images, instructions)

    def forward(self, images, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Same as `encode` (gradients follow ``cfg.freeze``)."""
        return self.encode(images, instructions)

    def encode(
        self, images: Sequence[Sequence[np.ndarray]] | None, instructions: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode B samples.

        Args:
            images: B lists of camera views, each uint8 (H, W, 3) RGB, row 0 = top; views are
                resized to ``side x side`` (252 for image_size 256) and give `tokens_per_view`
                tokens each. A sample with an empty list is encoded from its instruction alone.
                Ignored (may be None) when ``cfg.use_images`` is False.
            instructions: B strings, truncated to ``cfg.max_text_tokens`` tokens.

        Returns:
            tokens: float32 (B, L, D) hidden states of layer ``select_layer`` over the whole chat
                prompt (system turn, vision tokens, instruction, generation prompt), right-padded
                with zeros; on the backbone's device.
            mask: bool (B, L), True on valid tokens.

        Runs in ``cfg.dtype`` whatever autocast context the caller is in.
        """
        inputs = self._prepare(images, instructions)
        grad = torch.is_grad_enabled() and not self.cfg.freeze
        # cfg.dtype alone sets the numerics (a caller's autocast would make cached and fresh features differ)
        with torch.set_grad_enabled(grad), torch.autocast(self.device.type, enabled=False):
            out = self.model(**inputs, use_cache=False)
        mask = inputs["attention_mask"].bool()
        tokens = out.last_hidden_state.float() * mask[..., None]
        return tokens, mask


_DROPPED_LAYER = re.compile(r"(?:^|\.)layers\.(\d+)\.")


def _check_loading_info(info: dict, model_dir: Path, keep: int) -> None:
    """Refuse checkpoints with missing weights (they would stay random); log unexpected extras."""
    missing = [k for k in info.get("missing_keys", ()) if not k.startswith("lm_head.")]
    if missing:
        raise ValueError(
            f"{model_dir} lacks {len(missing)} weights of the Qwen2.5-VL model (e.g. {missing[:3]}); "
            "the safetensors files are incomplete or from another architecture: copy the full checkpoint"
        )

    def dropped(key: str) -> bool:
        match = _DROPPED_LAYER.search(key)
        return match is not None and "visual" not in key and int(match.group(1)) >= keep

    extra = [k for k in info.get("unexpected_keys", ()) if not dropped(k)]
    if extra:
        logger.warning(
            "%s: %d checkpoint tensors not used by the model, e.g. %s", model_dir, len(extra), extra[:3]
        )


def build_vlm_backbone(cfg: VLMConfig) -> VLMBackbone:
    """Load the Qwen2.5-VL backbone described by `cfg` (the tiny build is made on demand).

    Layers above ``cfg.select_layer`` are never materialised: the config is truncated before
    loading (their checkpoint tensors are skipped). Nothing is downloaded (``local_files_only``).
    """
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
    from transformers.utils import logging as hf_logging

    model_dir = (
        ensure_tiny_qwen25vl(cfg.tiny_dir, cfg.tiny) if cfg.is_tiny else check_model_dir(cfg.model_path)
    )
    if (model_dir / TINY_MARKER_FILE).is_file():
        logger.warning(
            "VLM backbone %s is the TINY Qwen2.5-VL with RANDOM weights (tests/demo only)", model_dir
        )
    hf_config = Qwen2_5_VLConfig.from_pretrained(model_dir, local_files_only=True)
    if hf_config.model_type != "qwen2_5_vl":
        raise ValueError(
            f"{model_dir}/config.json has model_type {hf_config.model_type!r}, expected 'qwen2_5_vl'"
        )
    text_config = hf_config.text_config
    n_layers = text_config.num_hidden_layers
    keep = n_layers if cfg.select_layer is None else cfg.select_layer
    if keep > n_layers:
        raise ValueError(
            f"vlm.select_layer={cfg.select_layer} but {model_dir} has {n_layers} LLM layers; "
            f"choose 0..{n_layers} (or None for the full model)"
        )
    text_config.num_hidden_layers = keep
    text_config.layer_types = list(text_config.layer_types)[:keep]
    if hasattr(text_config, "max_window_layers") and text_config.max_window_layers is not None:
        text_config.max_window_layers = min(text_config.max_window_layers, keep)
    image_params = ImageParams.from_dir(model_dir)
    vision = hf_config.vision_config
    if (vision.patch_size, vision.spatial_merge_size, vision.temporal_patch_size) != (
        image_params.patch_size,
        image_params.merge_size,
        image_params.temporal_patch_size,
    ):
        raise ValueError(
            f"{model_dir}: preprocessor_config.json patch/merge/temporal sizes {image_params} disagree with "
            f"config.json vision_config ({vision.patch_size}, {vision.spatial_merge_size}, {vision.temporal_patch_size})"
        )
    verbosity = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()  # the skipped upper layers are reported as unused weights
    try:
        full, info = Qwen2_5_VLForConditionalGeneration.from_pretrained(
            model_dir,
            config=hf_config,
            dtype=_torch_dtype(cfg.dtype),
            local_files_only=True,
            attn_implementation=cfg.attn_implementation,
            output_loading_info=True,
        )
    finally:
        hf_logging.set_verbosity(verbosity)
    _check_loading_info(info, model_dir, keep)
    model = full.model
    del full
    if keep < n_layers:
        model.language_model.norm = nn.Identity()  # hidden_states[k] of the full model is pre-norm
    tokenizer = _load_tokenizer(model_dir)
    backbone = VLMBackbone(cfg, model, tokenizer, image_params, hash_model_dir(model_dir))
    logger.info(
        "VLM backbone from %s: %d/%d LLM layers, hidden %d, %s, %d tokens per %dpx view, frozen=%s",
        model_dir,
        keep,
        n_layers,
        backbone.hidden_size,
        cfg.dtype,
        backbone.tokens_per_view,
        backbone.side,
        cfg.freeze,
    )
    return backbone
