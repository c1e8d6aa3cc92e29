"""Small building blocks shared by the action experts: attention with key masks, FFN, embeddings,
packed <-> padded conversion of per-sample point sets, and masked / per-sample reductions."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "CrossAttention",
    "FeedForward",
    "SelfAttention",
    "masked_mean",
    "packed_to_padded",
    "timestep_embedding",
]


def _key_mask(mask: torch.Tensor | None) -> torch.Tensor | None:
    """Key mask ``(B, Lk)`` bool (True = attend) -> SDPA boolean mask ``(B, 1, 1, Lk)``."""
    return None if mask is None else mask[:, None, None, :]


class CrossAttention(nn.Module):
    """Multi-head attention of queries ``(B, Lq, D)`` on a context ``(B, Lk, D_ctx)`` with a key mask."""

    def __init__(self, dim: int, ctx_dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"attention width {dim} must be divisible by num_heads {num_heads}")
        self.num_heads, self.dropout = num_heads, dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(ctx_dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(
        self,
        x: torch.Tensor,
        ctx: torch.Tensor,
        ctx_mask: torch.Tensor | None = None,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``kv``: ``project_kv(ctx)`` computed beforehand (reused when the context does not change)."""
        b, lq, d = x.shape
        h = self.num_heads
        q = self.q(x).view(b, lq, h, d // h).transpose(1, 2)  # (B, h, Lq, hd)
        k, v = self.project_kv(ctx) if kv is None else kv
        return self.proj(self.attend(q, k, v, ctx_mask).transpose(1, 2).reshape(b, lq, d))

    def project_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of the context ``(B, Lk, D_ctx)`` -> two ``(B, h, Lk, hd)`` views."""
        b, lk = ctx.shape[:2]
        d, h = self.q.out_features, self.num_heads
        k, v = self.kv(ctx).view(b, lk, 2, h, d // h).permute(2, 0, 3, 1, 4)
        return k, v

    def attend(
        self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, ctx_mask: torch.Tensor | None
    ) -> torch.Tensor:
        """``q (B, h, Lq, hd)`` on ``k, v (B, h, Lk, hd)`` -> ``(B, h, Lq, hd)`` (before ``proj``)."""
        return F.scaled_dot_product_attention(
            q, k, v, attn_mask=_key_mask(ctx_mask), dropout_p=self.dropout if self.training else 0.0
        )


class SelfAttention(nn.Module):
    """Multi-head self-attention over ``(B, L, D)`` with an optional key mask ``(B, L)``."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"attention width {dim} must be divisible by num_heads {num_heads}")
        self.num_heads, self.dropout = num_heads, dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        b, n, d = x.shape
        h = self.num_heads
        q, k, v = self.qkv(x).view(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4)  # (B, h, L, hd) each
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=_key_mask(mask), dropout_p=self.dropout if self.training else 0.0
        )
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class FeedForward(nn.Module):
    """``Linear(D, r·D) -> GELU -> Linear(r·D, D)`` (dropout after each)."""

    def __init__(self, dim: int, ratio: float, dropout: float = 0.0):
        super().__init__()
        hidden = max(int(dim * ratio), 1)
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(F.gelu(self.fc1(x)))))


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding ``(..., dim)`` of (continuous) times ``t (...)``."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float().unsqueeze(-1) * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


def packed_to_padded(offset: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gather index ``(B, N_max)`` into packed rows and its validity mask ``(B, N_max)``.

    ``offset (B,)`` cumulative counts. Invalid slots index row 0 (mask them). One host
    synchronisation (``N_max``) per call: compute it once per point set, not per block.
    """
    start = torch.cat([offset.new_zeros(1), offset[:-1]])
    counts = offset - start
    n_max = int(counts.max())
    ar = torch.arange(n_max, device=offset.device)
    valid = ar.unsqueeze(0) < counts.unsqueeze(1)  # (B, N_max)
    idx = torch.where(valid, start.unsqueeze(1) + ar, torch.zeros_like(ar))
    return idx, valid


def masked_mean(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of ``x (B, H, ...)`` over the entries where ``valid (B, H)`` is True (0 if none)."""
    w = valid.to(x.dtype).reshape(*valid.shape, *([1] * (x.dim() - valid.dim())))
    denom = (w.expand_as(x).sum()).clamp_min(1.0)
    return (x * w).sum() / denom
