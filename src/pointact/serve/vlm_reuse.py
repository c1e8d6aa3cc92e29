"""Server-side reuse of the frozen VLM's tokens between requests.

The VLM of PointACT is frozen and sees only the instruction and the camera images, which change
slowly compared with the control rate; the expert needs the current point cloud and state at
every call. :class:`VLMTokenReuse` keeps the backbone's last output and puts it into the batch as
precomputed ``vlm_tokens`` / ``vlm_mask`` (the policy batch contract allows them), recomputing
it only when the instruction changes, when the kept tokens are older than ``max_age_s``, or after
:meth:`reset` (a new episode). The expert runs on every call. Batches of one (the server's).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

logger = logging.getLogger(__name__)

__all__ = ["VLMTokenReuse"]


@dataclass
class VLMTokenReuse:
    """Cache of one VLM encoding (see the module docstring).

    Attributes:
        max_age_s: seconds a VLM encoding is reused for the same instruction (> 0).
        hits / misses: requests served from the cache / that ran the VLM.
    """

    max_age_s: float
    hits: int = 0
    misses: int = 0

    def __post_init__(self) -> None:
        if not self.max_age_s > 0:
            raise ValueError(f"max_age_s must be > 0 seconds (use no reuse instead of 0), got {self.max_age_s}")
        self._key: tuple[str, ...] | None = None
        self._at = 0.0
        self._tokens: Any = None
        self._mask: Any = None

    def fill(self, policy: Any, batch: dict[str, Any]) -> dict[str, Any]:
        """``batch`` with ``vlm_tokens (1, L, D)`` / ``vlm_mask (1, L)`` from the cache or a fresh encode."""
        backbone = getattr(policy, "vlm_backbone", None)
        if backbone is None or not getattr(policy, "vlm_frozen", False) or "vlm_tokens" in batch:
            return batch  # nothing to reuse: no backbone, a trained VLM, or tokens already given
        import torch

        key = tuple(batch["instruction"])
        now = time.monotonic()
        if self._key != key or now - self._at > self.max_age_s:
            images = batch.get("images") or [[] for _ in key]
            with torch.no_grad():
                self._tokens, self._mask = backbone.encode(images, list(key))
            self._key, self._at = key, now
            self.misses += 1
        else:
            self.hits += 1
        return {**batch, "vlm_tokens": self._tokens, "vlm_mask": self._mask}

    def reset(self) -> None:
        """Forget the kept encoding (the next request runs the VLM)."""
        self._key = None
