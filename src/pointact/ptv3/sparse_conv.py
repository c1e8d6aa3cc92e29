"""Submanifold 3x3x3 sparse convolution without spconv: gather + one GEMM, both ways.

Forward: ``out[i] = sum_k W_k · x[nbr[i, k]] + b`` — the 27 neighbour rows of each point are
gathered into ``(N, 27·C_in)`` and multiplied by the weight viewed as ``(C_out, 27·C_in)``.
Backward is a gather too: the neighbour relation is symmetric (``nbr[i, k] = j`` iff
``nbr[j, 26 - k] = i``), so ``grad_x[j] = sum_k W_k^T · g[nbr[j, 26 - k]]`` is one more gather-GEMM.

On CPU in float32/float64 on sparse clouds (fewer than half of the 27 neighbours occupied on average,
typical of sampled tabletop clouds: ~3 at full resolution) the convolution instead runs per kernel
offset over the existing (point, neighbour) pairs only: ``out = x W_centre^T + sum_k
index_add(i_k, x[j_k] W_k^T)`` (autograd through gathers and GEMMs), several times fewer FLOPs. The
sum order differs from the single GEMM (float32 differences ~1e-6). Low-precision GEMMs (autocast
bf16/fp16) keep the single gather-GEMM: it accumulates in float32 and is fast with AMX.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.weak import WeakTensorKeyDictionary

__all__ = ["SubMConv3d", "submconv3d"]


def _gather_rows(x: Tensor, neighbors: Tensor) -> Tensor:
    """``x (N, C)``, ``neighbors (N, 27)`` with N = missing -> ``(N, 27·C)`` (missing rows are 0)."""
    padded = torch.cat([x, x.new_zeros(1, x.shape[1])], dim=0)
    return padded.index_select(0, neighbors.reshape(-1)).view(neighbors.shape[0], -1)


_CENTRE = 13  # kernel offset (0, 0, 0): every point is its own neighbour
_PAIRS: WeakTensorKeyDictionary = WeakTensorKeyDictionary()  # neighbour table -> its pairs (lives with it)


def _neighbor_pairs(neighbors: Tensor) -> tuple[tuple[Tensor, ...], tuple[Tensor, ...], bool] | None:
    """Per kernel offset ``k``: rows ``i_k`` and neighbours ``j_k`` (``nbr[i_k, k] = j_k``), and whether
    the pair path pays off (mean occupancy < 13.5 of 27). Cached per neighbour table: one host sync."""
    cached = _PAIRS.get(neighbors)
    if cached is None:
        n = neighbors.shape[0]
        k_idx, i_idx = (neighbors < n).t().nonzero(as_tuple=True)  # grouped by k
        j_idx = neighbors[i_idx, k_idx]
        counts = torch.bincount(k_idx, minlength=27).tolist()
        cached = (i_idx.split(counts), j_idx.split(counts), 2 * sum(counts) < 27 * n)
        _PAIRS[neighbors] = cached
    return cached


def _submconv3d_pairs(feat: Tensor, weight: Tensor, rows: tuple[Tensor, ...], cols: tuple[Tensor, ...]) -> Tensor:
    """``feat (N, C_in)``, ``weight (C_out, 27, C_in)`` -> ``(N, C_out)`` over existing pairs only."""
    w = weight.unbind(1)  # 27 x (C_out, C_in); one UnbindBackward gathers their gradients
    out = feat @ w[_CENTRE].t()
    for k in range(27):  # fixed kernel offsets, not points or samples
        if k != _CENTRE and rows[k].numel() > 0:
            out.index_add_(0, rows[k], feat[cols[k]] @ w[k].t())
    return out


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
        if pairs is not None and pairs[2]:
            out = _submconv3d_pairs(feat.to(dtype), w, pairs[0], pairs[1])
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
