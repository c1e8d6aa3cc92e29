"""Load and save PTv3 weights: release torch files and ``config.json`` + ``model.safetensors`` dirs."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .config import PTv3Config
from .model import PointTransformerV3

__all__ = ["CheckpointMismatchError", "load_pretrained", "load_state_dict", "save_pretrained", "strip_prefixes"]

logger = logging.getLogger(__name__)

PREFIXES: tuple[str, ...] = ("module.student.backbone.", "module.", "backbone.")
"""Key prefixes removed from checkpoint keys (longest first, repeatedly)."""


class CheckpointMismatchError(ValueError):
    """The checkpoint does not fit the model; lists missing, unexpected and wrong-shape keys."""

    def __init__(self, missing: list[str], unexpected: list[str], wrong_shape: list[tuple[str, tuple, tuple]]):
        self.missing = missing
        self.unexpected = unexpected
        self.wrong_shape = wrong_shape
        lines = ["checkpoint does not match the model:"]

        def section(title: str, items: list[str]) -> None:
            if items:
                lines.append(f"  {title} ({len(items)}):")
                lines.extend(f"    {item}" for item in items[:20])
                if len(items) > 20:
                    lines.append(f"    ... and {len(items) - 20} more")

        section("missing in checkpoint", missing)
        section("unexpected in checkpoint", unexpected)
        section("wrong shape (checkpoint vs model)", [f"{k}: {a} vs {b}" for k, a, b in wrong_shape])
        lines.append("check that the config matches the weights (channels, depths, in_channels, enc_mode)")
        super().__init__("\n".join(lines))


def strip_prefixes(state_dict: Mapping[str, Tensor], prefixes: tuple[str, ...] = PREFIXES) -> dict[str, Tensor]:
    """Remove training-wrapper prefixes (``module.``, ``module.student.backbone.``, ``backbone.``)."""
    out = {}
    for key, value in state_dict.items():
        changed = True
        while changed:
            changed = False
            for prefix in prefixes:
                if key.startswith(prefix):
                    key = key[len(prefix):]
                    changed = True
        out[key] = value
    return out


def load_state_dict(model: PointTransformerV3, state_dict: Mapping[str, Tensor], strict: bool = True) -> None:
    """Load ``state_dict`` (prefixes stripped) into ``model``; raise :class:`CheckpointMismatchError`
    on shape mismatches, and on missing/unexpected keys when ``strict``."""
    state_dict = strip_prefixes(state_dict)
    own = model.state_dict()
    missing = sorted(k for k in own if k not in state_dict)
    unexpected = sorted(k for k in state_dict if k not in own)
    wrong = sorted(
        (k, tuple(v.shape), tuple(own[k].shape)) for k, v in state_dict.items()
        if k in own and tuple(v.shape) != tuple(own[k].shape)
    )
    if wrong or (strict and (missing or unexpected)):
        raise CheckpointMismatchError(missing, unexpected, wrong)
    if missing or unexpected:
        logger.warning("non-strict load: %d missing, %d unexpected keys", len(missing), len(unexpected))
    model.load_state_dict({k: v for k, v in state_dict.items() if k in own}, strict=False)


def _read(path: Path, map_location: str | torch.device) -> tuple[dict[str, Any], dict[str, Tensor]]:
    if path.is_dir():
        cfg_path, weights_path = path / "config.json", path / "model.safetensors"
        if not cfg_path.is_file() or not weights_path.is_file():
            raise FileNotFoundError(f"{path} must hold config.json and model.safetensors")
        from safetensors.torch import load_file

        with cfg_path.open() as f:
            config = json.load(f)
        return config, load_file(str(weights_path), device=str(map_location))
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, Mapping) or "state_dict" not in ckpt:
        raise ValueError(f"{path}: expected a dict with 'config' and 'state_dict' (a release checkpoint)")
    config = ckpt.get("config")
    if config is None:
        raise ValueError(f"{path} has no 'config'; pass config=PTv3Config(...) to load_pretrained")
    return dict(config), dict(ckpt["state_dict"])


def load_pretrained(
    path: str | Path,
    config: PTv3Config | None = None,
    strict: bool = True,
    map_location: str | torch.device = "cpu",
    **overrides: Any,
) -> PointTransformerV3:
    """Build a :class:`PointTransformerV3` from a checkpoint and load its weights.

    Args:
        path: a release torch file (a dict with ``config`` = reference constructor kwargs and
            ``state_dict``; read with ``weights_only=True``) or a directory with ``config.json`` and
            ``model.safetensors``.
        config: use this config instead of the stored one.
        strict: require exactly matching keys (shape mismatches always raise).
        overrides: config fields overriding the stored ones (e.g. ``depth_mode="batch_global"``).

    Raises:
        CheckpointMismatchError: a readable report of missing / unexpected / wrong-shape keys.
    """
    path = Path(path)
    raw_config, state_dict = _read(path, map_location)
    if config is None:
        config = PTv3Config.from_dict(raw_config, **overrides)
    model = PointTransformerV3(config)
    load_state_dict(model, state_dict, strict=strict)
    return model


def save_pretrained(model: PointTransformerV3, directory: str | Path) -> Path:
    """Write ``config.json`` and ``model.safetensors`` into ``directory`` (created if needed)."""
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    with (directory / "config.json").open("w") as f:
        json.dump(model.config.to_dict(), f, indent=1)
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(tensors, str(directory / "model.safetensors"))
    return directory
