"""On-disk cache of frozen-VLM features per dataset frame.

Layout beside a dataset::

    <root>/<identity[:16]>/identity.json        # the backbone's full identity (checked on open)
    <root>/<identity[:16]>/<key[:2]>/<key>.safetensors   # "tokens": float32 (L_valid, D)

``key`` = sha256 of the frame content (instruction + every view's shape and bytes; the views are
left out when the backbone ignores images). Each backbone identity has its own namespace, so a
cache written by another backbone (weights, layer, dtype, image size, prompt) is never read.
Files are written to a temporary name and renamed: readers never see partial files, and
concurrent writers of the same key write identical content.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from pointact.vlm.backbone import VLMBackbone
from pointact.vlm.preprocess import validate_inputs

__all__ = ["VLMFeatureCache", "frame_key"]

logger = logging.getLogger(__name__)

_IDENTITY_FILE = "identity.json"


def frame_key(views: Sequence[np.ndarray] | None, instruction: str) -> str:
    """sha256 hex of one frame's VLM input: the instruction and each view's shape + bytes (`views` may be None)."""
    digest = hashlib.sha256()
    text = instruction.encode("utf-8")
    digest.update(len(text).to_bytes(8, "little"))
    digest.update(text)
    for view in views or ():
        digest.update(repr((view.shape, str(view.dtype))).encode())
        digest.update(np.ascontiguousarray(view).tobytes())
    return digest.hexdigest()


class VLMFeatureCache:
    """Read-through cache in front of `VLMBackbone.encode` for a frozen backbone.

    Args:
        root: cache directory, typically ``<dataset>/vlm_cache``.
        backbone: a frozen backbone (``cfg.freeze=True``); its `identity` selects the namespace.

    Raises:
        ValueError: if the backbone is not frozen, or the namespace directory holds a different
            identity (a prefix collision or a hand-edited cache: delete that directory).
    """

    def __init__(self, root: str | os.PathLike, backbone: VLMBackbone):
        if not backbone.cfg.freeze:
            raise ValueError(
                "VLMFeatureCache needs a frozen backbone: features of an unfrozen VLM change during training; "
                "set vlm.freeze=True or do not use the feature cache"
            )
        self.backbone = backbone
        self.identity = backbone.identity
        self.root = Path(root)
        self.dir = self.root / self.identity[:16]
        self.hits = 0
        self.misses = 0
        record = {"identity": self.identity, **backbone.identity_dict}
        ident_file = self.dir / _IDENTITY_FILE
        if ident_file.is_file():
            stored = json.loads(ident_file.read_text())
            if stored.get("identity") != self.identity:
                raise ValueError(
                    f"feature cache {self.dir} was written by another backbone (identity {stored.get('identity')!r}, "
                    f"this backbone {self.identity!r}); delete {self.dir} to rebuild it"
                )
        else:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._atomic_write(ident_file, json.dumps(record, indent=2, sort_keys=True).encode())
        others = [p.parent.name for p in self.root.glob(f"*/{_IDENTITY_FILE}") if p.parent != self.dir]
        if others:
            logger.info(
                "VLM feature cache %s: %s also holds features of %d other backbone(s) %s, not used here",
                self.dir.name,
                self.root,
                len(others),
                sorted(others),
            )

    def _atomic_write(self, path: Path, data: bytes) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    def path_for(self, key: str) -> Path:
        return self.dir / key[:2] / f"{key}.safetensors"

    def key(self, views: Sequence[np.ndarray] | None, instruction: str) -> str:
        """The frame key under this backbone (views are ignored when it does not use images)."""
        return frame_key(views if self.backbone.cfg.use_images else None, instruction)

    def _load(self, key: str) -> torch.Tensor | None:
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        path = self.path_for(key)
        if not path.is_file():
            return None
        try:
            tokens = load_file(path)["tokens"]
        except (SafetensorError, OSError, KeyError) as err:
            logger.warning("unreadable VLM cache entry %s (%s); recomputing", path, err)
            return None
        if tokens.dim() != 2 or tokens.shape[1] != self.backbone.hidden_size or tokens.dtype != torch.float32:
            logger.warning(
                "VLM cache entry %s has shape %s %s; recomputing", path, tuple(tokens.shape), tokens.dtype
            )
            return None
        return tokens

    def _store(self, key: str, tokens: torch.Tensor) -> None:
        from safetensors.torch import save

        self._atomic_write(self.path_for(key), save({"tokens": tokens.detach().cpu().contiguous()}))

    def encode(
        self, images: Sequence[Sequence[np.ndarray]] | None, instructions: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`VLMBackbone.encode` through the cache: hits are read from disk, misses encoded in one batch and stored.

        Returns:
            tokens: float32 (B, L, D) right-padded with zeros, on CPU; L = longest valid length.
            mask: bool (B, L).
        """
        use_images = self.backbone.cfg.use_images
        validate_inputs(images, instructions, use_images)
        keys = [
            self.key(images[b] if images is not None else None, text) for b, text in enumerate(instructions)
        ]
        found = [self._load(k) for k in keys]
        missing = [b for b, t in enumerate(found) if t is None]
        if missing:
            sub_images = [images[b] for b in missing] if use_images else None
            tokens, mask = self.backbone.encode(sub_images, [instructions[b] for b in missing])
            tokens, lengths = tokens.detach().cpu(), mask.sum(dim=1).cpu()
            for row, b in enumerate(missing):
                found[b] = tokens[row, : lengths[row]].clone()
                self._store(keys[b], found[b])
        self.misses += len(missing)
        self.hits += len(keys) - len(missing)
        return _pad(found)

    def __repr__(self) -> str:
        return f"VLMFeatureCache({str(self.dir)!r}, hits={self.hits}, misses={self.misses})"


def _pad(rows: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    lengths = torch.tensor([r.shape[0] for r in rows])
    tokens = torch.nn.utils.rnn.pad_sequence(rows, batch_first=True)  # (B, L, D), zeros past each length
    mask = torch.arange(tokens.shape[1])[None, :] < lengths[:, None]
    return tokens, mask
