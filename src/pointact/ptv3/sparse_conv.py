"""Submanifold 3x3x3 sparse convolution without spconv: gather + one GEMM, both ways.

Forward: ``out[i] = sum_k W_k · x[nbr[i, k]] + b`` — the 27 neighbour rows of each point are
gathered into ``(N, 27·C_in)`` and multiplied by the weight viewed as ``(C_out, 27·C_in)``.
Backward is a gather too: the neighbour relation is symmetric (``nbr[i, k] = j`` iff
``nbr[j, 26 - k] = i``), so ``grad_x[j] = sum_k W_k^T · g[nbr[j, 26 - k]]`` is one more gather-GEMM.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["SubMConv3d", "submconv3d"]


def _gather_rows(x: Tensor, neighbors: Tensor) -> Tensor:
    """``x (N, C)``, ``neighbors (N, 27)`` with N = missing -> ``(N, 27·C)`` (missing rows are 0)."""
    padded = torch.cat([x, x.new_zeros(1, x.shape[1])], dim=0)
    return padded.index_select(0, neighbors.reshape(-1)).view(neighbors.shape[0], -1)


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
