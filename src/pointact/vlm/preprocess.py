"""Image and prompt preprocessing for Qwen2.5-VL without torchvision.

The image path reproduces transformers' ``Qwen2VLImageProcessorPil`` for square inputs (PIL bicubic
resize to a multiple of patch * merge, rescale 1/255, CLIP mean/std, the patch layout of
``patchify``) but normalises and patchifies all views of a batch at once.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "ImageParams",
    "build_prompt_ids",
    "preprocess_views",
    "snap_image_size",
    "tokens_per_view",
    "validate_inputs",
]

_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass(frozen=True)
class ImageParams:
    """What the vision tower expects (from preprocessor_config.json, checked against config.json)."""

    patch_size: int = 14
    merge_size: int = 2
    temporal_patch_size: int = 2
    image_mean: tuple[float, float, float] = _CLIP_MEAN
    image_std: tuple[float, float, float] = _CLIP_STD

    @classmethod
    def from_dir(cls, model_dir: Path) -> ImageParams:
        data = json.loads((model_dir / "preprocessor_config.json").read_text())
        return cls(
            patch_size=int(data.get("patch_size", 14)),
            merge_size=int(data.get("merge_size", 2)),
            temporal_patch_size=int(data.get("temporal_patch_size", 2)),
            image_mean=tuple(float(v) for v in data.get("image_mean", _CLIP_MEAN)),
            image_std=tuple(float(v) for v in data.get("image_std", _CLIP_STD)),
        )


def snap_image_size(image_size: int, factor: int) -> int:
    """Side length a square `image_size` image is resized to: the nearest multiple of `factor`.

    Same rounding as transformers' ``smart_resize`` for a square image (256 -> 252 for factor 28).
    """
    return max(factor, round(image_size / factor) * factor)


def validate_inputs(
    images: Sequence[Sequence[np.ndarray]] | None, instructions: Sequence[str], use_images: bool
) -> None:
    """Raise ValueError naming the bad sample/view if `images`/`instructions` break the encode contract."""
    if isinstance(instructions, str) or not isinstance(instructions, Sequence):
        raise ValueError(
            f"instructions must be a list of strings (one per sample), got {type(instructions).__name__}; "
            "wrap a single instruction in a list"
        )
    if len(instructions) == 0:
        raise ValueError("instructions is empty: encode needs at least one sample (a list of B strings)")
    for b, text in enumerate(instructions):
        if not isinstance(text, str):
            raise ValueError(f"instructions[{b}] must be a str, got {type(text).__name__}")
    if not use_images:
        if images is not None and len(images) != len(instructions):
            raise ValueError(
                f"images has {len(images)} samples but instructions has {len(instructions)}; "
                "pass one list of views per instruction (or images=None with use_images=False)"
            )
        return
    if images is None:
        raise ValueError(
            "images is None but vlm.use_images=True; pass per-sample view lists or set use_images=False"
        )
    if len(images) != len(instructions):
        raise ValueError(
            f"images has {len(images)} samples but instructions has {len(instructions)}; "
            "pass one list of camera views per instruction"
        )
    for b, views in enumerate(images):
        if isinstance(views, np.ndarray) or not isinstance(views, Sequence):
            raise ValueError(
                f"images[{b}] must be a list of views (uint8 arrays (H, W, 3)), got {type(views).__name__}; "
                "wrap a single view in a list"
            )
        for v, view in enumerate(views):
            if not isinstance(view, np.ndarray):
                raise ValueError(f"images[{b}][{v}] must be a numpy array, got {type(view).__name__}")
            if view.dtype != np.uint8:
                raise ValueError(
                    f"images[{b}][{v}] must be uint8 RGB in [0, 255], got dtype {view.dtype}; "
                    "convert with (img * 255).round().astype(np.uint8) for [0, 1] floats"
                )
            if view.ndim != 3 or view.shape[2] != 3 or view.shape[0] < 1 or view.shape[1] < 1:
                raise ValueError(
                    f"images[{b}][{v}] must have shape (H, W, 3) RGB, got {view.shape}; "
                    "drop alpha channels and stack grayscale to 3 channels"
                )


def _resize_square(view: np.ndarray, side: int) -> np.ndarray:
    if view.shape[0] == side and view.shape[1] == side:
        return view
    from PIL import Image

    return np.asarray(Image.fromarray(view).resize((side, side), resample=Image.Resampling.BICUBIC))


def preprocess_views(
    views: Sequence[np.ndarray], side: int, params: ImageParams
) -> tuple[np.ndarray, np.ndarray]:
    """Turn V views into Qwen2.5-VL vision-tower input.

    Args:
        views: V uint8 arrays (H, W, 3), RGB, row 0 = top; any size (resized to `side` x `side`,
            PIL bicubic).
        side: target side, a multiple of patch_size * merge_size.
        params: patch/merge/temporal sizes and normalisation.

    Returns:
        pixel_values: float32 (V * g * g, 3 * T * p * p) with g = side / p, patches of each view in
            merge-window order (the layout of transformers' processor).
        grid_thw: int64 (V, 3), rows (1, g, g).
    """
    p, m, t = params.patch_size, params.merge_size, params.temporal_patch_size
    if side % (p * m):
        raise ValueError(f"side {side} must be a multiple of patch_size * merge_size = {p * m}")
    g = side // p
    stack = np.stack([_resize_square(np.ascontiguousarray(v), side) for v in views])  # (V, S, S, 3) uint8
    x = stack.astype(np.float32) * np.float32(1.0 / 255.0)
    x = (x - np.asarray(params.image_mean, np.float32)) / np.asarray(params.image_std, np.float32)
    n = x.shape[0]
    x = x.transpose(0, 3, 1, 2)  # (V, C, S, S)
    x = x.reshape(n, 3, g // m, m, p, g // m, m, p)  # (V, C, gh/m, m, p, gw/m, m, p)
    x = x.transpose(0, 2, 5, 3, 6, 1, 4, 7)  # (V, gh/m, gw/m, m, m, C, p, p)
    x = np.broadcast_to(x[:, :, :, :, :, :, None], (*x.shape[:6], t, p, p))  # (V, ..., C, T, p, p)
    pixel_values = np.ascontiguousarray(x.reshape(n * g * g, 3 * t * p * p))
    grid_thw = np.tile(np.array([[1, g, g]], dtype=np.int64), (n, 1))
    return pixel_values, grid_thw


def build_prompt_ids(
    instruction_ids: Sequence[Sequence[int]],
    views_per_sample: Sequence[int],
    tokens_per_view: int,
    special: dict[str, int],
    system_ids: Sequence[int],
    newline_ids: Sequence[int],
    user_ids: Sequence[int],
    assistant_ids: Sequence[int],
) -> list[list[int]]:
    """Token ids of the Qwen2.5-VL chat prompt, one list per sample.

    Layout (the chat template with the generation prompt)::

        [<|im_start|>system\\n{system}<|im_end|>\\n] <|im_start|>user\\n
        (<|vision_start|> <|image_pad|> x tokens_per_view <|vision_end|>) x views {instruction}
        <|im_end|>\\n<|im_start|>assistant\\n
    """
    im_start, im_end = special["<|im_start|>"], special["<|im_end|>"]
    prefix: list[int] = []
    if system_ids:
        prefix = [im_start, *system_ids, im_end, *newline_ids]
    prefix += [im_start, *user_ids]
    vision = [
        special["<|vision_start|>"],
        *([special["<|image_pad|>"]] * tokens_per_view),
        special["<|vision_end|>"],
    ]
    suffix = [im_end, *newline_ids, im_start, *assistant_ids]
    return [
        prefix + vision * n_views + list(ids) + suffix
        for ids, n_views in zip(instruction_ids, views_per_sample)
    ]


def tokens_per_view(side: int, params: ImageParams) -> int:
    """LLM tokens per view after the 2x2 merge: (side / (patch * merge))^2 (81 for 252 px)."""
    return (side // (params.patch_size * params.merge_size)) ** 2
