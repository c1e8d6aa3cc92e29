"""Building blocks of PTv3 (v3m2). Parameter names follow the reference ``state_dict`` layout.

Modules take and return :class:`~pointact.ptv3.structure.Point` where they change geometry
(``Embedding`` works on features), or ``(feat, point)`` where they only transform features, so a
wrapper (e.g. the PointACT expert) can reuse the pieces: ``SerializedAttention.qkv`` / ``.proj``,
:func:`patch_attention`, ``Block.cpe_forward``, ``Block.norm1`` / ``norm2`` / ``mlp``.
No module mutates itself in ``forward``.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .sparse_conv import SubMConv3d
from .structure import PatchLayout, Point, QueryTrim, batch_to_offset

__all__ = [
    "MLP",
    "Block",
    "DropPath",
    "Embedding",
    "GridPooling",
    "GridUnpooling",
    "LayerScale",
    "SerializedAttention",
    "patch_attention",
    "trimmed_attention",
]


class DropPath(nn.Module):
    """Stochastic depth on ``(N, C)`` rows: in training each row (point) is dropped with prob. ``p``
    and the rest scaled by ``1 / (1 - p)`` (timm semantics on packed points, like the reference)."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = float(p)

    def forward(self, x: Tensor) -> Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"p={self.p}"


class LayerScale(nn.Module):
    """Per-channel scale ``gamma (C,)`` (reference key ``ls{1,2}.0.gamma``)."""

    def __init__(self, channels: int, init_value: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((channels,), float(init_value)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class MLP(nn.Module):
    """``fc1 -> GELU -> dropout -> fc2 -> dropout``."""

    def __init__(self, channels: int, hidden_channels: int, drop: float = 0.0) -> None:
        super().__init__()
        self.fc1 = nn.Linear(channels, hidden_channels)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_channels, channels)
        self.drop = nn.Dropout(drop)

    def forward(self, x: Tensor) -> Tensor:
        return self.drop(self.fc2(self.drop(self.act(self.fc1(x)))))


class Embedding(nn.Module):
    """Stem ``Linear(in_channels, C) -> LayerNorm -> GELU`` with an optional mask token ``(1, C)``."""

    def __init__(self, in_channels: int, channels: int, mask_token: bool = False) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.stem = nn.Sequential(
            OrderedDict(linear=nn.Linear(in_channels, channels), norm=nn.LayerNorm(channels), act=nn.GELU())
        )
        self.mask_token = nn.Parameter(torch.zeros(1, channels)) if mask_token else None

    def forward(self, feat: Tensor, mask: Tensor | None = None) -> Tensor:
        """``feat (N, in_channels)`` [+ ``mask (N,) bool``] -> ``(N, C)``."""
        x = self.stem(feat)
        if mask is not None:
            if self.mask_token is None:
                raise ValueError("point.mask is set but the model has no mask token; build it with mask_token=True")
            x = torch.where(mask[:, None], self.mask_token.to(x.dtype), x)
        return x


def patch_attention(
    qkv: Tensor,
    layout: PatchLayout,
    num_heads: int,
    scale: float | None = None,
    dropout_p: float = 0.0,
    upcast: bool = False,
) -> Tensor:
    """Serialized patch self-attention with ``F.scaled_dot_product_attention``.

    Args:
        qkv: (N, 3·C) packed projections, channel layout ``(3, heads, head_dim)`` like the reference.
        layout: the stage's :class:`PatchLayout` for the block's curve order.
        num_heads: heads H (C divisible by H).
        scale: softmax scale (default ``head_dim ** -0.5``).
        dropout_p: attention dropout (pass 0 in eval).
        upcast: compute the attention in float32.

    Returns:
        (N, C) attention output per point (before the output projection).

    Where the layout has a :class:`~pointact.ptv3.structure.QueryTrim`, the tail patches attend
    with only the queries whose outputs are kept (same outputs, fewer query rows).
    """
    c3 = qkv.shape[1]
    c = c3 // 3
    head_dim = c // num_heads
    trim = layout.query_trim
    x = qkv[trim.index] if trim is not None else layout.gather(qkv)  # (P, W, 3C)
    p, w = x.shape[0], x.shape[1]
    x = x.view(p, w, 3, num_heads, head_dim).permute(2, 0, 3, 1, 4)  # (3, P, H, W, hd)
    q, k, v = x.unbind(0)
    if upcast:
        q, k, v = q.float(), k.float(), v.float()
    if trim is None:
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=layout.attn_mask(), dropout_p=dropout_p, scale=scale
        )  # (P, H, W, hd)
        out = out.transpose(1, 2).reshape(p, w, c).to(qkv.dtype)  # (P, W, C)
        return layout.scatter(out)
    mask = trim.valid[:, None, None, :] if layout.has_padding else None
    rows = trimmed_attention(q, k, v, trim, mask, dropout_p, scale)
    return torch.cat([r.transpose(1, 2).reshape(-1, c) for r in rows]).to(qkv.dtype)[trim.output_rows(w)]


def trimmed_attention(
    q: Tensor, k: Tensor, v: Tensor, trim: QueryTrim, attn_mask: Tensor | None, dropout_p: float, scale: float | None
) -> tuple[Tensor, Tensor]:
    """SDPA over the patches of ``trim``'s order, the tail patches with their last queries only.

    ``q, k, v``: (P, H, L, hd) with ``L = W + T`` (the W slots, then T >= 0 appended tokens that
    every patch keeps as queries); ``attn_mask``: (P, 1, 1, L) bool key mask in ``trim``'s order,
    or None. Returns the full patches' ``(P_f, H, L, hd)`` and the tail patches'
    ``(P - P_f, H, R + T, hd)`` outputs (R = ``trim.query_width``).
    """
    pf = trim.num_full
    mask = None if attn_mask is None else attn_mask[:pf]  # tail patches hold n > K points: never padded
    full = F.scaled_dot_product_attention(q[:pf], k[:pf], v[:pf], attn_mask=mask, dropout_p=dropout_p, scale=scale)
    start = trim.index.shape[1] - trim.query_width
    tail = F.scaled_dot_product_attention(q[pf:, :, start:], k[pf:], v[pf:], dropout_p=dropout_p, scale=scale)
    return full, tail


class SerializedAttention(nn.Module):
    """Multi-head self-attention inside serialized windows of ``patch_size`` points.

    ``forward(feat (N, C), point) -> (N, C)`` uses ``point.patch_layout(order_index, patch_size)``.
    """

    def __init__(
        self,
        channels: int,
        num_heads: int,
        patch_size: int,
        qkv_bias: bool = True,
        qk_scale: float | None = None,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        order_index: int = 0,
        upcast_attention: bool = False,
    ) -> None:
        super().__init__()
        if channels % num_heads != 0:
            raise ValueError(f"channels {channels} must be divisible by num_heads {num_heads}")
        self.channels = channels
        self.num_heads = num_heads
        self.patch_size = patch_size
        self.order_index = order_index
        self.scale = qk_scale if qk_scale is not None else (channels // num_heads) ** -0.5
        self.attn_drop = attn_drop
        self.upcast_attention = upcast_attention
        self.qkv = nn.Linear(channels, channels * 3, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)
        self.proj_drop = nn.Dropout(proj_drop)

    def layout(self, point: Point) -> PatchLayout:
        """This block's (cached) patch layout on ``point``."""
        if point.serialized_order is None:
            raise ValueError("point is not serialized; the encoder serializes it before the blocks")
        order_index = self.order_index % point.serialized_order.shape[0]
        return point.patch_layout(order_index, self.patch_size)

    def forward(self, feat: Tensor, point: Point) -> Tensor:
        out = patch_attention(
            self.qkv(feat),
            self.layout(point),
            self.num_heads,
            scale=self.scale,
            dropout_p=self.attn_drop if self.training else 0.0,
            upcast=self.upcast_attention,
        )
        return self.proj_drop(self.proj(out))


class Block(nn.Module):
    """PTv3 block: ``x += xCPE(x)``; ``x += DropPath(Attn(LN(x)))``; ``x += DropPath(MLP(LN(x)))``
    (pre-norm; with ``pre_norm=False`` the norms follow the residual adds).

    xCPE = ``cpe.0`` SubMConv3d -> ``cpe.1`` Linear -> ``cpe.2`` LayerNorm.
    """

    def __init__(
        self,
        channels: int,
        num_heads: int,
        patch_size: int,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        qk_scale: float | None = None,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        drop_path: float = 0.0,
        layer_scale: float | None = None,
        pre_norm: bool = True,
        order_index: int = 0,
        upcast_attention: bool = False,
    ) -> None:
        super().__init__()
        self.channels = channels
        self.pre_norm = pre_norm
        self.cpe = nn.ModuleList([SubMConv3d(channels, channels), nn.Linear(channels, channels),
                                  nn.LayerNorm(channels)])
        self.norm1 = nn.Sequential(nn.LayerNorm(channels))
        self.ls1 = nn.Sequential(LayerScale(channels, layer_scale)) if layer_scale is not None else nn.Identity()
        self.attn = SerializedAttention(
            channels, num_heads, patch_size, qkv_bias=qkv_bias, qk_scale=qk_scale, attn_drop=attn_drop,
            proj_drop=proj_drop, order_index=order_index, upcast_attention=upcast_attention,
        )
        self.norm2 = nn.Sequential(nn.LayerNorm(channels))
        self.ls2 = nn.Sequential(LayerScale(channels, layer_scale)) if layer_scale is not None else nn.Identity()
        self.mlp = nn.Sequential(MLP(channels, int(channels * mlp_ratio), drop=proj_drop))
        self.drop_path = DropPath(drop_path)
        self._ptv3_children = tuple(self._modules)  # what a subclass adds after this is not PTv3's

    def ptv3_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters of the PTv3 block itself, without the branches a subclass adds."""
        for name in self._ptv3_children:
            yield from self._modules[name].parameters()

    def cpe_forward(self, feat: Tensor, point: Point) -> Tensor:
        """xCPE branch: (N, C) -> (N, C), to be added to ``feat``."""
        conv, linear, norm = self.cpe
        return norm(linear(conv(feat, point.neighbors())))

    def forward(self, point: Point) -> Point:
        x = point.feat
        x = x + self.cpe_forward(x, point)
        h = self.norm1(x) if self.pre_norm else x
        x = x + self.drop_path(self.ls1(self.attn(h, point)))
        if not self.pre_norm:
            x = self.norm1(x)
        h = self.norm2(x) if self.pre_norm else x
        x = x + self.drop_path(self.ls2(self.mlp(h)))
        if not self.pre_norm:
            x = self.norm2(x)
        return point.with_feat(x)


class GridPooling(nn.Module):
    """Pool ``grid_coord // stride`` cells: ``Linear -> segment max -> LayerNorm -> GELU``; coords
    are averaged; the result is re-serialized. Pooled rows are sorted by (batch, x, y, z).

    The returned point keeps ``pooling_parent`` (the input point) and ``pooling_inverse``
    ((N_parent,) row each parent point was pooled into) for :class:`GridUnpooling`.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: int = 2,
        orders: tuple[str, ...] = ("z", "z-trans", "hilbert", "hilbert-trans"),
        depth_mode: str = "per_sample",
        shuffle_orders: bool = True,
    ) -> None:
        super().__init__()
        self.stride = stride
        self.orders = tuple(orders)
        self.depth_mode = depth_mode
        self.shuffle_orders = shuffle_orders
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = nn.Sequential(nn.LayerNorm(out_channels))
        self.act = nn.GELU()

    def forward(self, point: Point) -> Point:
        grid = torch.div(point.grid_coord, self.stride, rounding_mode="floor")  # (N, 3), < 2**16
        key = (point.batch << 48) | (grid[:, 0] << 32) | (grid[:, 1] << 16) | grid[:, 2]
        cells, cluster, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
        m = cells.shape[0]
        mask16 = (1 << 16) - 1
        grid_coord = torch.stack([(cells >> 32) & mask16, (cells >> 16) & mask16, cells & mask16], dim=1)
        batch = cells >> 48
        x = self.proj(point.feat)  # (N, C_out)
        pooled = x.new_zeros(m, x.shape[1]).scatter_reduce(
            0, cluster[:, None].expand_as(x), x, "amax", include_self=False
        )  # (M, C_out)
        coord = point.coord.new_zeros(m, 3).index_add_(0, cluster, point.coord) / counts[:, None].to(
            point.coord.dtype
        )
        feat = self.act(self.norm(pooled))
        pooled_point = Point(
            coord=coord,
            feat=feat,
            offset=batch_to_offset(batch, point.num_samples),
            batch=batch,
            grid_coord=grid_coord,
            grid_size=point.grid_size * self.stride,
            pooling_parent=point,
            pooling_inverse=cluster,
        )
        return pooled_point.serialize(
            self.orders, self.depth_mode, shuffle=self.shuffle_orders and self.training
        )


class GridUnpooling(nn.Module):
    """Back to the parent point: ``parent.feat = proj_skip(parent.feat) + proj(feat)[inverse]``,
    each projection ``Linear -> LayerNorm -> GELU`` (reference ``SerializedUnpooling``)."""

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int) -> None:
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(in_channels, out_channels), nn.LayerNorm(out_channels), nn.GELU())
        self.proj_skip = nn.Sequential(
            nn.Linear(skip_channels, out_channels), nn.LayerNorm(out_channels), nn.GELU()
        )

    def forward(self, point: Point) -> Point:
        parent, inverse = point.pooling_parent, point.pooling_inverse
        if parent is None or inverse is None:
            raise ValueError("GridUnpooling needs a point produced by GridPooling (pooling_parent is None)")
        feat = self.proj_skip(parent.feat) + self.proj(point.feat)[inverse]
        return parent.with_feat(feat)
