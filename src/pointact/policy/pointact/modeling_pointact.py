"""PointACT: the point-action expert (PTv3 U-Net with action tokens in every window) + heads.

Action tokens ``Z_a (B, 1+H, D_l)`` = [state token (MLP on the normalised state); H learned
chunk-position embeddings] travel through every block of every encoder and decoder stage:

``PointActionBlock`` (a ``pointact.ptv3.Block`` with an action branch):
  1. ``x_p += xCPE(x_p)`` (points only);
  2. bottleneck window self-attention: for every serialized window ``k`` of a sample,
     ``[Z_p^{W_k}; Z_a]`` goes through one shared attention (batched SDPA over
     ``(P, heads, W+1+H, hd)``, padded slots masked); points take their window's output, the
     action outputs are averaged over the sample's windows (``Ẑ_a = 1/K Σ_k``, a segment mean);
  3. separate LayerNorm/FFN for points and actions;
  4. cross-attention: action tokens (and, with ``cross_attn_points``, points, padded per sample)
     attend to the projected VLM tokens (key-masked by ``vlm_mask``), then an FFN for actions.

Between stages ``ActionPooling`` projects the action tokens like ``GridPooling`` projects the points
(``Linear D_{l-1}->D_l, LN, GELU``); the decoder's ``ActionUnpooling`` merges skip and up projections
like ``GridUnpooling``.

``PointACTExpert`` *is* a ``pointact.ptv3.PointTransformerV3``: the network builds its blocks and
pooling companions through ``PointActionFactory`` (a ``BlockFactory``) and threads the action
tokens through its ``forward_embedded`` hooks, so the point path has the PTv3 modules, options and
parameter names (``embedding.*``, ``enc.enc{s}.down.*``, ``enc.enc{s}.block{i}.*``,
``dec.dec{s}.up.*``, ...): a PTv3 checkpoint initialises it (``pretrained_ptv3_path``); action
parts (``*_a``, ``cross``, ``state_mlp``, ``chunk_embed``) start from scratch.

Cost: one attention per window with W+H+1 tokens, i.e. linear in the number of windows.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from pointact.policy.base import Policy, PolicyContext, load_ptv3_into
from pointact.policy.layers import CrossAttention, FeedForward, packed_to_padded
from pointact.policy.pointact.configuration_pointact import PointACTConfig
from pointact.policy.pointact.heads import PointClassificationHead, RegressionHead
from pointact.ptv3.model import BlockFactory, PointTransformerV3
from pointact.ptv3.modules import MLP, Block, SerializedAttention, trimmed_attention
from pointact.ptv3.structure import PatchLayout, Point, grid_sample

__all__ = [
    "ActionPooling",
    "ActionUnpooling",
    "PointACTExpert",
    "PointACTPolicy",
    "PointActionBlock",
    "PointActionFactory",
    "VLMCrossBlock",
]

logger = logging.getLogger(__name__)


@dataclass(eq=False)
class _WindowLayout:
    """A stage's :class:`~pointact.ptv3.structure.PatchLayout` with ``T`` action slots per window.

    Attributes:
        index: (P, W+T) int64 rows of the table ``[point rows (N); action rows (B·T)]``: the
            window's points, then its sample's action tokens.
        mask: (P, 1, 1, W+T) bool SDPA key mask (in ``index``'s window order), or None when no window
            is padded.
        slot_patch / slot_pos: (N,) int64 window and position that write each point's output.
        output_rows: with the layout's query trim (``index`` then in :class:`~pointact.ptv3.structure.QueryTrim`'s order),
            (N,) row of each point's output in the packed attention rows; else None.
    """

    index: torch.Tensor
    mask: torch.Tensor | None
    slot_patch: torch.Tensor
    slot_pos: torch.Tensor
    output_rows: torch.Tensor | None = None


def _window_layout(point: Point, attn: SerializedAttention, t: int) -> tuple[PatchLayout, _WindowLayout]:
    """The block's patch layout and its action-extended form, cached per stage, curve order, window
    size and ``T`` (no host sync beyond the patch layout's own)."""
    layout = attn.layout(point)
    key = ("policy_window", attn.order_index % point.serialized_order.shape[0], attn.patch_size, t)
    lay = point.cache.get(key)
    if lay is None:
        n, w = point.num_points, layout.width
        trim = layout.query_trim
        index, valid, patch_batch = (trim.index, trim.valid, trim.patch_batch) if trim else (
            layout.index, layout.valid, layout.patch_batch)
        act = n + patch_batch[:, None] * t + torch.arange(t, device=index.device)  # (P, T)
        mask = None
        if layout.has_padding:
            mask = torch.cat([valid, valid.new_ones(layout.num_patches, t)], 1)[:, None, None, :]
        lay = _WindowLayout(index=torch.cat([index, act], 1), mask=mask,
                            slot_patch=layout.point_slot // w, slot_pos=layout.point_slot % w,
                            output_rows=trim.output_rows(w, t) if trim else None)
        point.cache[key] = lay
    return layout, lay


@dataclass(eq=False)
class _CrossLayout:
    """Query rows ``[action tokens (B·T); points (N)]`` (either part may be absent) of a stage,
    packed as ``(B, L)`` per sample for an attention on the sample's context.

    Attributes:
        length: L query slots per sample (``T`` + ``N_max`` if points are included).
        q_index: (B, L) int64 rows of the row table (padding repeats a valid row), or None when the
            table already is that layout (one sample, or action tokens only).
        out_index: (R,) int64 flat slots of ``(B·L)`` holding each table row's output, or None.
    """

    length: int
    q_index: torch.Tensor | None
    out_index: torch.Tensor | None


def _cross_layout(point: Point, t: int, points: bool) -> _CrossLayout:
    """Cached per stage, ``T`` and ``points``; one host synchronisation (``N_max``) per stage."""
    b, n = point.num_samples, point.num_points
    if not points:
        return _CrossLayout(length=t, q_index=None, out_index=None)
    key = ("policy_cross", t)
    lay = point.cache.get(key)
    if lay is not None:
        return lay
    if b == 1:
        lay = _CrossLayout(length=t + n, q_index=None, out_index=None)
    else:
        idx, valid = packed_to_padded(point.offset)  # (B, N_max)
        length = t + idx.shape[1]
        dev = idx.device
        act = torch.arange(b * t, device=dev).view(b, t)
        q_index = torch.cat([act, torch.where(valid, b * t + idx, b * t)], 1)  # (B, L)
        sample = torch.arange(b, device=dev)
        act_out = (sample[:, None] * length + torch.arange(t, device=dev)).reshape(-1)  # (B·T,)
        start = point.offset - torch.diff(point.offset, prepend=point.offset.new_zeros(1))
        pos = torch.arange(n, device=dev) - start[point.batch]
        lay = _CrossLayout(length=length, q_index=q_index,
                           out_index=torch.cat([act_out, point.batch * length + t + pos]))
    point.cache[key] = lay
    return lay


class VLMCrossBlock(nn.Module):
    """Action tokens (and optionally points) attend to the VLM context, then an action FFN.

    Points share the cross-attention weights with the action tokens (own LayerNorm, no extra
    FFN: the next block's point FFN follows); they are padded per sample so each point sees
    only its own sample's VLM tokens.
    """

    def __init__(self, dim: int, ctx_dim: int, heads: int, mlp_ratio: float, points: bool, dropout: float):
        super().__init__()
        self.norm_a = nn.LayerNorm(dim)
        self.attn = CrossAttention(dim, ctx_dim, heads, dropout)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = FeedForward(dim, mlp_ratio, dropout)
        self.norm_p = nn.LayerNorm(dim) if points else None

    def forward(
        self, z_a: torch.Tensor, point: Point, x_p: torch.Tensor, ctx: torch.Tensor, ctx_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``z_a (B, T, D)``, ``x_p (N, D)`` packed, ``ctx (B, L, Dc)``, ``ctx_mask (B, L)``.

        Keys/values of the context are projected once. Without autograd, action tokens and points
        go through one query projection, one attention (queries ``(B, T + N_max)`` per sample: rows
        never see each other, only their sample's context) and one output projection; with autograd
        they stay two attentions, so parameters that cannot reach the loss keep ``grad=None``.
        """
        attn = self.attn
        b, t, d = z_a.shape
        k, v = attn.project_kv(ctx)  # (B, heads, Lk, hd) each
        if self.norm_p is None or torch.is_grad_enabled():
            q_a = attn.q(self.norm_a(z_a)).reshape(b * t, d)
            z_a = z_a + self._attend(q_a, _cross_layout(point, t, False), k, v, ctx_mask).view(b, t, d)
            z_a = z_a + self.ff(self.norm_ff(z_a))
            if self.norm_p is not None:
                x_p = x_p + self._attend(attn.q(self.norm_p(x_p)), _cross_layout(point, 0, True), k, v, ctx_mask)
            return z_a, x_p
        lay = _cross_layout(point, t, True)
        rows = torch.cat([self.norm_a(z_a).reshape(b * t, d), self.norm_p(x_p)], 0)  # (B·T + N, D)
        out = self._attend(attn.q(rows), lay, k, v, ctx_mask)  # (B·T + N, D)
        z_a = z_a + out[: b * t].view(b, t, d)
        z_a = z_a + self.ff(self.norm_ff(z_a))
        return z_a, x_p + out[b * t:]

    def _attend(
        self, q: torch.Tensor, lay: _CrossLayout, k: torch.Tensor, v: torch.Tensor, ctx_mask: torch.Tensor
    ) -> torch.Tensor:
        """Projected query rows ``(R, D)`` -> attention output rows after ``proj``, ``(R, D)``."""
        attn = self.attn
        b, heads, _, hd = k.shape
        d = heads * hd
        q = q.view(b, lay.length, d) if lay.q_index is None else q[lay.q_index]  # (B, L, D)
        out = attn.attend(q.view(b, lay.length, heads, hd).transpose(1, 2), k, v, ctx_mask)  # (B, heads, L, hd)
        out = out.transpose(1, 2).reshape(b * lay.length, d)
        return attn.proj(out if lay.out_index is None else out[lay.out_index])


class PointActionBlock(Block):
    """A PTv3 ``Block`` whose window attention also carries the sample's action tokens."""

    def __init__(
        self,
        channels: int,
        num_heads: int,
        patch_size: int,
        *,
        ctx_dim: int,
        action_mlp_ratio: float,
        cross_mlp_ratio: float,
        cross_attn: bool,
        cross_attn_points: bool,
        dropout: float,
        **block_kw,
    ):
        super().__init__(channels, num_heads, patch_size, **block_kw)
        self.norm1_a = nn.LayerNorm(channels)
        self.norm2_a = nn.LayerNorm(channels)
        self.mlp_a = MLP(channels, int(channels * action_mlp_ratio), drop=dropout)
        self.cross = (
            VLMCrossBlock(channels, ctx_dim, num_heads, cross_mlp_ratio, cross_attn_points, dropout)
            if cross_attn
            else None
        )

    def forward_pa(
        self, point: Point, z_a: torch.Tensor, ctx: torch.Tensor | None, ctx_mask: torch.Tensor | None
    ) -> tuple[Point, torch.Tensor]:
        """``point`` (feat ``(N, C)``), ``z_a (B, T, C)`` -> updated point and action tokens.

        One qkv projection over ``[points; action tokens]``, one gather into ``(P, W+T, 3C)``
        windows, one SDPA; each point reads its writing window's output, the action outputs are
        averaged over the sample's windows. ``ctx=None`` skips the cross-attention; with ``T = 0``
        and no context this is the plain PTv3 ``Block`` (``forward(point)``) through this code.
        """
        attn = self.attn
        x = point.feat
        x = x + self.cpe_forward(x, point)
        b, t = z_a.shape[:2]
        c, heads = self.channels, attn.num_heads
        hd = c // heads
        layout, lay = _window_layout(point, attn, t)
        rows = torch.cat([self.norm1(x), self.norm1_a(z_a).reshape(b * t, c)], 0)  # (N + B·T, C)
        qkv = attn.qkv(rows)[lay.index]  # (P, W+T, 3C)
        p, length = lay.index.shape
        q, k, v = qkv.view(p, length, 3, heads, hd).permute(2, 0, 3, 1, 4).unbind(0)  # (P, heads, W+T, hd)
        if attn.upcast_attention:
            q, k, v = q.float(), k.float(), v.float()
        dropout_p = attn.attn_drop if self.training else 0.0
        w = layout.width
        trim = layout.query_trim
        if trim is not None:  # tail windows attend with the queries they write (and the actions)
            full, tail = trimmed_attention(q, k, v, trim, lay.mask, dropout_p, attn.scale)
            r = trim.query_width
            flat_full, flat_tail = (o.transpose(1, 2).reshape(-1, c) for o in (full, tail))
            out_p = torch.cat([flat_full, flat_tail])[lay.output_rows]  # (N, C)
            out_a = torch.cat([flat_full.view(-1, length, c)[:, w:], flat_tail.view(-1, r + t, c)[:, r:]])
            out_a = layout.mean_over_patches(out_a.to(x.dtype), trimmed=True)  # (B, T, C)
            return self._finish(point, x, z_a, out_p, out_a, ctx, ctx_mask)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=lay.mask, dropout_p=dropout_p, scale=attn.scale
        )  # (P, heads, W+T, hd)
        if torch.is_grad_enabled():  # (P·(W+T), C) rows: a cheap row-scatter backward
            flat = out.transpose(1, 2).reshape(p * length, c)
            out_p = flat[lay.slot_patch * length + lay.slot_pos]  # (N, C): the writing window
            out_a = layout.mean_over_patches(flat.view(p, length, c)[:, w:].to(x.dtype))  # (B, T, C)
        else:  # gather straight from the SDPA layout, no (P, W+T, C) copy
            out_p = out[lay.slot_patch, :, lay.slot_pos].reshape(x.shape[0], c)  # (N, C)
            out_a = layout.mean_over_patches(out[:, :, w:].to(x.dtype))  # (B, heads, T, hd): mean over windows
            out_a = out_a.transpose(1, 2).reshape(b, t, c)
        return self._finish(point, x, z_a, out_p, out_a, ctx, ctx_mask)

    def _finish(self, point: Point, x: torch.Tensor, z_a: torch.Tensor, out_p: torch.Tensor, out_a: torch.Tensor,
                ctx: torch.Tensor | None, ctx_mask: torch.Tensor | None) -> tuple[Point, torch.Tensor]:
        """The block after its window attention: projections, residuals, FFNs, the VLM cross-attention."""
        attn = self.attn
        if not torch.is_autocast_enabled(x.device.type):  # under autocast `proj` recasts anyway
            out_p = out_p.to(x.dtype)
        x = x + self.drop_path(self.ls1(attn.proj_drop(attn.proj(out_p))))
        z_a = z_a + attn.proj_drop(attn.proj(out_a))
        x = x + self.drop_path(self.ls2(self.mlp(self.norm2(x))))
        z_a = z_a + self.mlp_a(self.norm2_a(z_a))
        if self.cross is not None and ctx is not None:
            z_a, x = self.cross(z_a, point, x, ctx, ctx_mask)
        return point.with_feat(x), z_a


class ActionPooling(nn.Module):
    """Action tokens across a GridPooling: ``Linear(D_in, D_out) -> LayerNorm -> GELU``."""

    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(d_in, d_out), nn.LayerNorm(d_out), nn.GELU())

    def forward(self, z_a: torch.Tensor) -> torch.Tensor:
        return self.proj(z_a)


class ActionUnpooling(nn.Module):
    """Action tokens across a GridUnpooling: ``proj_skip(z_skip) + proj(z)``, each Linear-LN-GELU."""

    def __init__(self, d_in: int, d_skip: int, d_out: int):
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(d_in, d_out), nn.LayerNorm(d_out), nn.GELU())
        self.proj_skip = nn.Sequential(nn.Linear(d_skip, d_out), nn.LayerNorm(d_out), nn.GELU())

    def forward(self, z_a: torch.Tensor, z_skip: torch.Tensor) -> torch.Tensor:
        return self.proj_skip(z_skip) + self.proj(z_a)


class PointActionFactory(BlockFactory):
    """What the expert builds in the PTv3 network: ``PointActionBlock`` blocks (PTv3 options from
    ``ptv3``, action-branch options from the policy config) and the action tokens' ``down_a`` /
    ``up_a`` companions of every pooling / unpooling."""

    def __init__(self, cfg: PointACTConfig):
        self.cfg = cfg

    def block(self, **kwargs) -> PointActionBlock:
        cfg = self.cfg
        return PointActionBlock(
            **kwargs, ctx_dim=cfg.vlm_proj_dim, action_mlp_ratio=cfg.action_mlp_ratio,
            cross_mlp_ratio=cfg.cross_mlp_ratio, cross_attn=cfg.cross_attn, cross_attn_points=cfg.cross_attn_points,
            dropout=cfg.dropout,
        )

    def pooling_extras(self, in_channels: int, out_channels: int) -> dict[str, nn.Module]:
        return {"down_a": ActionPooling(in_channels, out_channels)}

    def unpooling_extras(self, in_channels: int, skip_channels: int, out_channels: int) -> dict[str, nn.Module]:
        return {"up_a": ActionUnpooling(in_channels, skip_channels, out_channels)}


@dataclass(frozen=True, eq=False)
class _ActionStream:
    """What travels with the points through the expert: action tokens ``z_a (B, T, D_s)`` and the
    VLM context ``ctx (B, L, Dc)`` / ``ctx_mask (B, L)`` (None: no cross-attention)."""

    z_a: torch.Tensor
    ctx: torch.Tensor | None
    ctx_mask: torch.Tensor | None


class PointACTExpert(PointTransformerV3):
    """The PTv3 U-Net point-action expert: a :class:`PointTransformerV3` of ``cfg.ptv3`` built with
    :class:`PointActionFactory`, whose action tokens ride the network's hooks.

    ``forward(coord (N,3), feat (N,C), offset (B,), state (B, state_dim), ctx (B,L,Dc), ctx_mask (B,L))``
    -> final ``Point`` (decoder output on the (grid-sampled) input points, feat ``(N', D_out)``)
    and action tokens ``(B, 1+H, D_out)``. Every PTv3 option means what it means in
    ``PointTransformerV3`` (the point path has the same modules, keys and drop-path rates;
    ``freeze_encoder`` freezes the PTv3 encoder parameters, not the action branch; ``layer_scale``
    and ``drop_path`` act on the point residuals, the action residuals have neither);
    ``pre_norm=False`` and ``enc_mode=True`` are refused.
    """

    def __init__(self, cfg: PointACTConfig):
        p = cfg.ptv3
        if not p.pre_norm:
            raise ValueError("PointACT needs ptv3.pre_norm=True (the action branch is pre-norm)")
        if p.enc_mode:
            raise ValueError(
                "PointACT needs the PTv3 U-Net decoder (final features on the input points): set ptv3.enc_mode=False "
                "and give dec_channels/dec_depths/dec_num_head/dec_patch_size"
            )
        super().__init__(p, PointActionFactory(cfg))
        self.policy_config = cfg
        self.grad_ckpt = cfg.gradient_checkpointing
        d0 = p.enc_channels[0]
        self.state_mlp = nn.Sequential(nn.Linear(cfg.state_dim, d0), nn.GELU(), nn.Linear(d0, d0))
        self.chunk_embed = nn.Parameter(torch.randn(cfg.chunk_size, d0) * 0.02)

    # -- hooks of PointTransformerV3.forward_embedded (carry None: the plain PTv3 path)
    def run_block(self, block: PointActionBlock, point: Point, carry: _ActionStream | None):  # type: ignore[override]
        if carry is None:
            return super().run_block(block, point, carry)
        args = (point, carry.z_a, carry.ctx, carry.ctx_mask)
        if self.grad_ckpt and self.training:
            point, z_a = checkpoint(block.forward_pa, *args, use_reentrant=False)
        else:
            point, z_a = block.forward_pa(*args)
        return point, replace(carry, z_a=z_a)

    def pool_carry(self, stage: nn.ModuleDict, carry: _ActionStream | None):
        return None if carry is None else replace(carry, z_a=stage["down_a"](carry.z_a))

    def unpool_carry(self, stage: nn.ModuleDict, carry: _ActionStream | None, skip: _ActionStream | None):
        return None if carry is None else replace(carry, z_a=stage["up_a"](carry.z_a, skip.z_a))

    def forward(  # type: ignore[override]
        self,
        coord: torch.Tensor,
        feat: torch.Tensor,
        offset: torch.Tensor,
        state: torch.Tensor,
        ctx: torch.Tensor,
        ctx_mask: torch.Tensor,
    ) -> tuple[Point, torch.Tensor]:
        grid = self.policy_config.grid_size_m
        keep, offset = grid_sample(coord, offset, grid)
        point = self.embed(Point.from_batch(coord[keep], feat[keep], offset, grid, validate=False))
        b = state.shape[0]
        z_a = torch.cat([self.state_mlp(state).unsqueeze(1), self.chunk_embed.expand(b, -1, -1)], 1)  # (B, 1+H, D0)
        point, stream = self.forward_embedded(point, _ActionStream(z_a.to(point.feat.dtype), ctx, ctx_mask))
        return point, stream.z_a

    def forward_points(self, point: Point) -> Point:
        """The point path alone (action branch off: no action tokens, no cross-attention) through the
        expert's own window attention: equals ``PointTransformerV3(cfg.ptv3)(point)`` on the same weights."""
        point = self.embed(point)
        no_tokens = point.feat.new_zeros(point.num_samples, 0, point.feat.shape[1])
        return self.forward_embedded(point, _ActionStream(no_tokens, None, None))[0]


class PointACTPolicy(Policy):
    """PointACT with a regression or point-anchored classification head (``config.head``)."""

    config_class = PointACTConfig

    def __init__(self, config: PointACTConfig):
        super().__init__(config)
        cfg = self.config
        self.expert = PointACTExpert(cfg)
        if cfg.pretrained_ptv3_path:
            self.ptv3_load_report = load_ptv3_into(self.expert, cfg.pretrained_ptv3_path)
        d = self.expert.out_channels
        if cfg.head == "regression":
            self.head = RegressionHead(d, cfg.action_dim, cfg.head_hidden, cfg.head_layers, cfg.dropout)
        else:
            c = cfg.classification
            self.head = PointClassificationHead(d, d, c.hidden, c.pos_bins, c.bin_size_m, c.rot_bins, cfg.dropout)
        self.predicts_robot_units = cfg.head == "classification"

    def gradient_checkpointing_enable(self) -> None:
        self.expert.grad_ckpt = True

    def _expert(self, ctx: PolicyContext) -> tuple[Point, torch.Tensor]:
        return self.expert(ctx.coord, ctx.feat, ctx.offset, ctx.state, ctx.vlm, ctx.vlm_mask)

    def compute_loss(self, ctx: PolicyContext, action: torch.Tensor, valid: torch.Tensor):
        point, z_a = self._expert(ctx)
        chunk = z_a[:, 1:]  # (B, H, D): drop the state token
        if self.config.head == "regression":
            pred = self.head(chunk)
            loss = RegressionHead.loss(pred.float(), action, valid, self.config.loss)
            return loss, {f"{self.config.loss}_loss": loss}
        out = self.head(point.feat, point.batch, chunk)
        return self.head.loss(out, point.coord.float(), point.batch, action, valid)

    @torch.no_grad()
    def predict_keyposes(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Classification head only: keyposes ``(B, H, 7)`` ``[xyz, euler xyz, open]`` in robot units
        (what :meth:`predict_action_chunk` returns) and their anchor points ``(B, H, 3)`` metres
        (:meth:`PointClassificationHead.anchor_points`)."""
        if self.config.head != "classification":
            raise ValueError(f"predict_keyposes needs the classification head; this policy has head={self.config.head!r}")
        if self.config.validate_inputs:
            self._validate(batch, training=False)
        ctx = self.build_context(batch)
        point, z_a = self._expert(ctx)
        out = self.head(point.feat, point.batch, z_a[:, 1:])
        coord = point.coord.float()
        return self.head.decode(out, coord, point.batch).float(), self.head.anchor_points(out, coord, point.batch)

    def predict_normalized(self, ctx: PolicyContext) -> torch.Tensor:
        point, z_a = self._expert(ctx)
        chunk = z_a[:, 1:]
        if self.config.head == "regression":
            return self.head(chunk)
        return self.head.decode(self.head(point.feat, point.batch, chunk), point.coord.float(), point.batch)
