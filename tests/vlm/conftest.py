"""Tiny Qwen2.5-VL built once per session (random weights, real tokenizer) and shared backbones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pointact.vlm import VLMConfig, build_vlm_backbone, make_tiny_qwen25vl


@pytest.fixture(scope="session")
def tiny_dir(tmp_path_factory) -> Path:
    return make_tiny_qwen25vl(tmp_path_factory.mktemp("vlm") / "tiny-qwen2.5-vl")


@pytest.fixture(scope="session")
def make_backbone(tiny_dir):
    """Factory: `make_backbone(**VLMConfig overrides)` on the session's tiny build, float32 by default."""
    built = {}

    def _make(**overrides):
        kwargs = {"tiny_dir": str(tiny_dir), "dtype": "float32", **overrides}
        key = tuple(sorted(kwargs.items()))
        if kwargs.get("freeze", True) is False:  # unfrozen ones get trained by tests: never share
            return build_vlm_backbone(VLMConfig(**kwargs))
        if key not in built:
            built[key] = build_vlm_backbone(VLMConfig(**kwargs))
        return built[key]

    return _make


@pytest.fixture(scope="session")
def backbone(make_backbone):
    return make_backbone()


@pytest.fixture(scope="session")
def random_views():
    """`random_views(seed, [(H, W), ...])` -> list of random uint8 RGB views (H, W, 3)."""

    def _views(seed: int, sizes: list[tuple[int, int]]) -> list[np.ndarray]:
        rng = np.random.default_rng(seed)
        return [rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8) for h, w in sizes]

    return _views
