"""Submanifold 3x3x3 sparse convolution without spconv: gather + one GEMM, both ways.

Forward: ``out[i] = sum_k W_k · x[nbr[i, k]] + b`` — the 27 neighbour rows of each point are
gathered into ``(N, 27·C_in)`` and multiplied by the weight viewed as ``(C_out, 27·C_in)``.
Backward is a gather too: the neighbour relation is symmetric (``nbr[i, k] = j`` iff
``nbr[j, 26 - k] = i``), so ``grad_x[j] = sum_k W_k^T · g[nbr[j, 26 - k]]`` is one more gather-GEMM.

On CPU in float32/float64 on sparse clouds (fewer than half of the 27 neighbours occupied on average,
typical of sampled tabletop clouds: ~3 at full resolution) the convolution instead runs per kernel
offset over the existing (point, neighbour) pairs only: ``out = x W_centre^T + sum_k
index_add(i_k, x[j_k] W_k^T)`` in one autograd Function (``_SubMConv3dPairsFunction``: no per-offset
autograd copies in the backward), several times fewer FLOPs. The
sum order differs from the single GEMM (float32 differences ~1e-6). Low-precision GEMMs (autocast
bf16/fp16) keep the single gather-GEMM: it accumulates in float32 and is fast with AMX.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable
from torch.utils.weak import WeakTensorKeyDictionary

__all__ = ["SubMConv3d", "submconv3d"]


def _gather_rows(x: Tensor, neighbors: Tensor) -> Tensor:
    """``x (N, C)``, ``neighbors (N, 27)`` with N = missing -> ``(N, 27·C)`` (missing rows are 0)."""
    padded = torch.cat([x, x.new_zeros(1, x.shape[1])], dim=0)
    return padded.index_select(0, neighbors.reshape(-1)).view(neighbors.shape[0], -1)


_CENTRE = 13  # kernel offset (0, 0, 0): every point is its own neighbour
_PAIRS: WeakTensorKeyDictionary = WeakTensorKeyDictionary()  # neighbour table -> its _Pairs (lives with it)


@dataclass(frozen=True, eq=False)
class _Pairs:
    """The existing (point, neighbour) pairs of a neighbour table, off-centre offsets only.

    Attributes:
        rows / cols: (P,) int64, ``nbr[rows[p], k] = cols[p]``, grouped by kernel offset ``k``.
        spans: ``(k, start, end)`` of every non-empty off-centre offset in ``rows`` / ``cols``.
        empty: the off-centre offsets without any pair (their weight gradient is 0).
        sparse: whether the pair path pays off (mean occupancy < 13.5 of 27).
    """

    rows: Tensor
    cols: Tensor
    spans: tuple[tuple[int, int, int], ...]
    empty: tuple[int, ...]
    sparse: bool


def _neighbor_pairs(neighbors: Tensor) -> _Pairs:
    """The :class:`_Pairs` of a neighbour table, cached with it: one host sync per table (stage)."""
    cached = _PAIRS.get(neighbors)
    if cached is None:
        n = neighbors.shape[0]
        occupied = neighbors < n
        occupied[:, _CENTRE] = False
        k_idx, i_idx = occupied.t().nonzero(as_tuple=True)  # grouped by k, rows ascending within k
        counts = torch.bincount(k_idx, minlength=27).tolist()
        spans, empty, start = [], [], 0
        for k, c in enumerate(counts):  # 27 kernel offsets, not points
            if c:
                spans.append((k, start, start + c))
            elif k != _CENTRE:
                empty.append(k)
            start += c
        cached = _Pairs(rows=i_idx, cols=neighbors[i_idx, k_idx], spans=tuple(spans), empty=tuple(empty),
                        sparse=2 * (sum(counts) + n) < 27 * n)
        _PAIRS[neighbors] = cached
    return cached


def _offset_gemms(src: Tensor, weight: Tensor, spans: tuple[tuple[int, int, int], ...], transpose: bool) -> Tensor:
    """Per-offset GEMMs of pair rows: ``out[s:e] = src[s:e] @ W_k^T`` (``@ W_k`` if ``transpose``),
    ``src (P, C)``, ``weight (C_out, 27, C_in)`` -> ``(P, C_in if transpose else C_out)``."""
    out = src.new_empty(src.shape[0], weight.shape[2] if transpose else weight.shape[0])
    for k, s, e in spans:  # fixed kernel offsets, not points or samples
        w = weight[:, k]  # (C_out, C_in) view
        torch.mm(src[s:e], w if transpose else w.t(), out=out[s:e])
    return out


class _SubMConv3dPairsFunction(torch.autograd.Function):
    """Submanifold convolution over the existing neighbour pairs, forward and backward.

    Forward: ``out = x W_c^T``, then one ``index_add`` of the per-offset products ``x[cols] W_k^T``
    at ``rows``. Backward without per-offset autograd copies: ``grad_x = g W_c`` plus one
    ``index_add`` of ``g[rows] W_k`` at ``cols`` (the transposed pairs: the kernel flipped over the
    same table), and ``grad_W[:, k] = g[rows_k]^T x[cols_k]`` written straight into a
    ``(C_out, 27, C_in)`` buffer (one GEMM per non-empty offset, zeros for the empty ones).
    First-order gradients only (no double backward).
    """

    @staticmethod
    def forward(ctx, feat: Tensor, weight: Tensor, pairs: _Pairs) -> Tensor:
        # shapes: feat is (N, C_in), weight is (C_out, 27, C_in) -> (N, C_out)
        out = torch.mm(feat, weight[:, _CENTRE].t())
        gathered = None
        if pairs.spans:
            gathered = feat.index_select(0, pairs.cols)  # (P, C_in)
            out.index_add_(0, pairs.rows, _offset_gemms(gathered, weight, pairs.spans, transpose=False))
        ctx.pairs = pairs
        ctx.save_for_backward(feat, weight, gathered)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        feat, weight, gathered = ctx.saved_tensors
        pairs: _Pairs = ctx.pairs
        g = grad_out.contiguous()
        g_rows = g.index_select(0, pairs.rows) if pairs.spans else None  # (P, C_out)
        grad_feat = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_feat = torch.mm(g, weight[:, _CENTRE])
            if g_rows is not None:
                grad_feat.index_add_(0, pairs.cols, _offset_gemms(g_rows, weight, pairs.spans, transpose=True))
        if ctx.needs_input_grad[1]:
            grad_weight = weight.new_empty(weight.shape)  # (C_out, 27, C_in)
            torch.mm(g.t(), feat, out=grad_weight[:, _CENTRE])
            for k, s, e in pairs.spans:
                torch.mm(g_rows[s:e].t(), gathered[s:e], out=grad_weight[:, k])
            for k in pairs.empty:
                grad_weight[:, k].zero_()
        return grad_feat, grad_weight, None


class _SubMConv3dFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feat: Tensor, weight: Tensor, neighbors: Tensor) -> Tensor:
        # shapes: feat is (N, C_in), weight is (C_out, 27, C_in), neighbors is (N, 27)
        ctx.save_for_backward(feat, weight, neighbors)
        c_out = weight.shape[0]
        return F.linear(_gather_rows(feat, neighbors), weight.reshape(c_out, -1))  # (N, C_out)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        feat, weight, neighbors = ctx.saved_tensors
        c_out, kvol, c_in = weight.shape
        grad_feat = grad_weight = None
        grad_out = grad_out.contiguous()
        if ctx.needs_input_grad[0]:
            mirrored = _gather_rows(grad_out, neighbors.flip(1))  # (N, 27·C_out), [j, k] = g[nbr[j, 26-k]]
            w_t = weight.permute(1, 0, 2).reshape(kvol * c_out, c_in)  # [(k, o), i] = W[o, k, i]
            grad_feat = mirrored @ w_t
        if ctx.needs_input_grad[1]:
            grad_weight = (grad_out.t() @ _gather_rows(feat, neighbors)).view(c_out, kvol, c_in)
        return grad_feat, grad_weight, None


def submconv3d(feat: Tensor, weight: Tensor, neighbors: Tensor, bias: Tensor | None = None) -> Tensor:
    """Functional submanifold convolution.

    Args:
        feat: (N, C_in) features of the active sites.
        weight: (C_out, 3, 3, 3, C_in) (spconv 2.x layout); ``weight[o, a, b, c, i]`` multiplies
            the input at neighbour ``(x + a - 1, y + b - 1, z + c - 1)`` (cross-correlation).
        neighbors: (N, 27) int64 from :func:`pointact.ptv3.structure.neighbor_table` (N = absent).
        bias: optional (C_out,).

    Returns:
        (N, C_out), outputs at the input sites only. Under autocast the GEMMs run in the autocast dtype.
    """
    if weight.dim() != 5 or weight.shape[1:4] != (3, 3, 3) or weight.shape[4] != feat.shape[1]:
        raise ValueError(
            f"weight must be (C_out, 3, 3, 3, C_in={feat.shape[1]}), got {tuple(weight.shape)}"
        )
    if neighbors.shape != (feat.shape[0], 27):
        raise ValueError(f"neighbors must be (N, 27) = ({feat.shape[0]}, 27), got {tuple(neighbors.shape)}")
    device_type = feat.device.type
    dtype = torch.get_autocast_dtype(device_type) if torch.is_autocast_enabled(device_type) else feat.dtype
    w = weight.reshape(weight.shape[0], 27, weight.shape[4]).to(dtype)
    with torch.autocast(device_type, enabled=False):
        # CPU only: on CUDA index_add_ accumulates with atomics (run-to-run nondeterministic sums)
        use_pairs = device_type == "cpu" and dtype in (torch.float32, torch.float64)
        pairs = _neighbor_pairs(neighbors) if use_pairs else None
        if pairs is not None and pairs.sparse:
            out = _SubMConv3dPairsFunction.apply(feat.to(dtype), w, pairs)
        else:
            out = _SubMConv3dFunction.apply(feat.to(dtype), w, neighbors)
        if bias is not None:
            out = out + bias.to(dtype)
    return out


class SubMConv3d(nn.Module):
    """Submanifold 3x3x3 convolution with the spconv ``SubMConv3d`` parameter layout.

    ``weight (C_out, 3, 3, 3, C_in)``, ``bias (C_out,)``; ``forward(feat (N, C_in), neighbors (N, 27))``.
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.weight = nn.Parameter(torch.empty(out_channels, 3, 3, 3, in_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        fan_in = 27 * self.in_channels
        bound = 1.0 / math.sqrt(fan_in)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, feat: Tensor, neighbors: Tensor) -> Tensor:
        return submconv3d(feat, self.weight, neighbors, self.bias)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size=3, bias={self.bias is not None}"
