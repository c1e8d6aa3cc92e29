"""Dataset normalisation statistics and the normaliser that policies carry in their checkpoints.

Statistics are computed once per dataset (``compute_norm_stats``) and stored inside every
checkpoint (``Normalizer`` registers them as buffers, so ``state_dict`` / safetensors carry
them): a checkpoint alone is enough for inference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

NormMode = Literal["mean_std", "quantile", "identity"]


@dataclass(frozen=True)
class NormStats:
    """Per-dimension statistics of one feature (e.g. ``state`` or ``action``).

    All arrays are float32 of shape ``(D,)`` in the feature's own units.
    """

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    def to_dict(self) -> dict[str, list[float]]:
        return {k: np.asarray(getattr(self, k), dtype=np.float64).tolist() for k in ("mean", "std", "q01", "q99")}

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        missing = [k for k in ("mean", "std", "q01", "q99") if k not in d]
        if missing:
            raise ValueError(f"normalisation stats are missing keys {missing}; recompute them with compute_norm_stats")
        return cls(**{k: np.asarray(d[k], dtype=np.float32) for k in ("mean", "std", "q01", "q99")})


def compute_norm_stats(values: np.ndarray) -> NormStats:
    """Statistics of ``values`` ``(N, D)`` (any leading dims are flattened into N)."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim < 2 or x.shape[0] == 0:
        raise ValueError(f"compute_norm_stats needs an (N, D) array with N > 0, got shape {x.shape}")
    x = x.reshape(-1, x.shape[-1])
    if not np.isfinite(x).all():
        raise ValueError("compute_norm_stats got NaN or inf values; clean the dataset first")
    return NormStats(
        mean=x.mean(0).astype(np.float32),
        std=x.std(0).astype(np.float32),
        q01=np.quantile(x, 0.01, axis=0).astype(np.float32),
        q99=np.quantile(x, 0.99, axis=0).astype(np.float32),
    )


class Normalizer(nn.Module):
    """Maps one feature between robot units and the network's normalised units.

    ``mean_std``: ``(x - mean) / std``; ``quantile``: ``[q01, q99] -> [-1, 1]``; ``identity``.
    Dimensions with (near) zero spread are passed through centred, never divided by ~0.
    The statistics are buffers: they travel with ``state_dict``.
    """

    def __init__(self, dim: int, mode: NormMode = "mean_std", eps: float = 1e-6):
        super().__init__()
        if mode not in ("mean_std", "quantile", "identity"):
            raise ValueError(f"normalisation mode must be mean_std, quantile or identity, got {mode!r}")
        self.dim, self.mode, self.eps = dim, mode, eps
        self.register_buffer("shift", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    def set_stats(self, stats: NormStats) -> None:
        if stats.mean.shape != (self.dim,):
            raise ValueError(f"stats have dimension {stats.mean.shape}, the normaliser expects ({self.dim},)")
        if self.mode == "mean_std":
            shift, scale = stats.mean, stats.std
        elif self.mode == "quantile":
            shift, scale = (stats.q99 + stats.q01) / 2, (stats.q99 - stats.q01) / 2
        else:
            shift, scale = np.zeros(self.dim, np.float32), np.ones(self.dim, np.float32)
        scale = np.where(np.abs(scale) < self.eps, 1.0, scale)
        self.shift.copy_(torch.as_tensor(shift, dtype=torch.float32))
        self.scale.copy_(torch.as_tensor(scale, dtype=torch.float32))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """``x (..., D)`` robot units -> normalised units."""
        return (x - self.shift.to(x.dtype)) / self.scale.to(x.dtype)

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """``x (..., D)`` normalised units -> robot units."""
        return x * self.scale.to(x.dtype) + self.shift.to(x.dtype)
