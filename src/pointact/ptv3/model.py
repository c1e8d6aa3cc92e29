"""Point Transformer V3 (Sonata/Concerto v3m2) encoder and U-Net decoder in pure PyTorch."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from .config import PTv3Config
from .modules import Block, Embedding, GridPooling, GridUnpooling
from .sparse_conv import SubMConv3d
from .structure import Point

__all__ = ["BlockFactory", "PointTransformerV3", "StageOutput"]


def _linspace(stop: float, n: int) -> list[float]:
    """Drop-path rates ``0 .. stop`` over ``n`` blocks (like ``torch.linspace(0, stop, n)``)."""
    return [stop * i / (n - 1) if n > 1 else 0.0 for i in range(n)]


@dataclass(eq=False)
class StageOutput:
    """Output of one encoder stage (rows: stage 0 = input order; s >= 1 sorted by (batch, x, y, z)).

    Attributes:
        feat: (N_s, D_s) features after the stage's last block.
        coord: (N_s, 3) metres (mean of pooled points for s >= 1).
        grid_coord: (N_s, 3) int64 voxel coordinates at ``grid_size * prod(stride[:s])``.
        offset: (B,) int64 cumulative per-sample counts.
        batch: (N_s,) int64 sample of each row.
        point: the full :class:`Point` (serialization, pooling inverse, caches).
    """

    feat: Tensor
    coord: Tensor
    grid_coord: Tensor
    offset: Tensor
    batch: Tensor
    point: Point


class BlockFactory:
    """Extension point: what :class:`PointTransformerV3` builds at each place of the network.

    The network calls ``block(**kwargs)`` for every encoder and decoder block with the keyword
    arguments of :class:`~pointact.ptv3.modules.Block`, all derived from the one
    :class:`PTv3Config` (so an option means the same in every network built on this class), and
    adds the modules of ``pooling_extras`` / ``unpooling_extras`` to a stage right after its
    ``down`` / ``up`` module (their keys become ``enc.enc{s}.<name>`` / ``dec.dec{s}.<name>``,
    built in that order, so seeded initialisation follows the layout). The default builds the plain
    PTv3; a wrapper (the PointACT expert) returns a ``Block`` subclass and its own pooling companions
    and runs them through the hooks of :meth:`PointTransformerV3.forward_embedded`.
    """

    def block(self, **kwargs: Any) -> Block:
        """One block; ``kwargs`` are :class:`Block`'s (channels, num_heads, patch_size, drop_path, ...)."""
        return Block(**kwargs)

    def pooling_extras(self, in_channels: int, out_channels: int) -> dict[str, nn.Module]:
        """Modules that travel with a ``GridPooling`` from width ``in_channels`` to ``out_channels``."""
        return {}

    def unpooling_extras(self, in_channels: int, skip_channels: int, out_channels: int) -> dict[str, nn.Module]:
        """Modules that travel with a ``GridUnpooling`` (``in_channels`` + ``skip_channels`` -> ``out_channels``)."""
        return {}


def _blocks(stage: nn.ModuleDict) -> list[Block]:
    """The blocks of a stage in order (``block0``, ``block1``, ...)."""
    return [m for name, m in stage.items() if name.startswith("block")]


class PointTransformerV3(nn.Module):
    """PTv3 (v3m2) built from a :class:`PTv3Config`; ``state_dict`` keys follow the release layout
    (``embedding.stem.linear.weight``, ``enc.enc{s}.block{i}.cpe.0.weight``, ``dec.dec{s}.up...``).

    ``forward(point) -> Point``: features on the last encoder stage (``enc_mode=True``) or back on
    the input points after the decoder. Orders are shuffled only in training and only if
    ``config.shuffle_orders``. ``freeze_encoder`` sets ``requires_grad=False`` on
    :meth:`encoder_parameters`.

    Extension: ``factory`` (a :class:`BlockFactory`) picks the blocks and pooling companions; a
    subclass threads its own per-sample state (``carry``) through :meth:`forward_embedded` by
    overriding :meth:`run_block`, :meth:`pool_carry` and :meth:`unpool_carry`.
    """

    def __init__(self, config: PTv3Config, factory: BlockFactory | None = None) -> None:
        super().__init__()
        self.config = config
        cfg = config
        factory = factory if factory is not None else BlockFactory()
        shuffle = cfg.shuffle_orders
        self.embedding = Embedding(cfg.in_channels, cfg.enc_channels[0], mask_token=cfg.mask_token)
        enc_rates = _linspace(cfg.drop_path, sum(cfg.enc_depths))
        self.enc = nn.ModuleDict()
        for s in range(cfg.num_stages):
            stage = nn.ModuleDict()
            if s > 0:
                stage["down"] = GridPooling(cfg.enc_channels[s - 1], cfg.enc_channels[s], cfg.stride[s - 1],
                                            cfg.order, cfg.depth_mode, shuffle)
                stage.update(factory.pooling_extras(cfg.enc_channels[s - 1], cfg.enc_channels[s]))
            first = sum(cfg.enc_depths[:s])
            for i in range(cfg.enc_depths[s]):
                stage[f"block{i}"] = factory.block(**self._block_kwargs(
                    cfg.enc_channels[s], cfg.enc_num_head[s], cfg.enc_patch_size[s], enc_rates[first + i], i
                ))
            if len(stage) > 0:
                self.enc[f"enc{s}"] = stage
        self.dec: nn.ModuleDict | None = None
        if not cfg.enc_mode:
            dec_rates = _linspace(cfg.drop_path, sum(cfg.dec_depths))
            dec_channels = [*cfg.dec_channels, cfg.enc_channels[-1]]
            self.dec = nn.ModuleDict()
            for s in reversed(range(cfg.num_stages - 1)):
                rates = dec_rates[sum(cfg.dec_depths[:s]): sum(cfg.dec_depths[: s + 1])][::-1]
                stage = nn.ModuleDict()
                stage["up"] = GridUnpooling(dec_channels[s + 1], cfg.enc_channels[s], dec_channels[s])
                stage.update(factory.unpooling_extras(dec_channels[s + 1], cfg.enc_channels[s], dec_channels[s]))
                for i in range(cfg.dec_depths[s]):
                    stage[f"block{i}"] = factory.block(**self._block_kwargs(
                        dec_channels[s], cfg.dec_num_head[s], cfg.dec_patch_size[s], rates[i], i
                    ))
                self.dec[f"dec{s}"] = stage
        if cfg.freeze_encoder:
            for p in self.encoder_parameters():
                p.requires_grad_(False)

    def _block_kwargs(self, channels: int, heads: int, patch: int, drop_path: float, i: int) -> dict[str, Any]:
        """:class:`Block` arguments of one block: every per-block PTv3 option is read here only."""
        cfg = self.config
        return dict(
            channels=channels, num_heads=heads, patch_size=patch, mlp_ratio=cfg.mlp_ratio, qkv_bias=cfg.qkv_bias,
            qk_scale=cfg.qk_scale, attn_drop=cfg.attn_drop, proj_drop=cfg.proj_drop, drop_path=drop_path,
            layer_scale=cfg.layer_scale, pre_norm=cfg.pre_norm, order_index=i % len(cfg.order),
            upcast_attention=cfg.upcast_attention or cfg.upcast_softmax,
        )

    def encoder_parameters(self) -> Iterator[nn.Parameter]:
        """The encoder's own PTv3 parameters (embedding, poolings, the blocks' PTv3 parts): what
        ``freeze_encoder`` freezes. Modules a :class:`BlockFactory` adds (pooling companions, a
        block subclass's extra branches) are not among them."""
        yield from self.embedding.parameters()
        for stage in self.enc.values():
            if "down" in stage:
                yield from stage["down"].parameters()
            for block in _blocks(stage):
                yield from block.ptv3_parameters()

    def cast_matmul_weights(self, dtype: torch.dtype = torch.bfloat16) -> PointTransformerV3:
        """Store the weights and biases of every Linear and SubMConv3d in ``dtype``, in place.

        For inference under ``torch.autocast(dtype=dtype)``: autocast would otherwise re-cast the
        float32 GEMM weights (almost all 207M parameters of Large) on every call. Outputs are identical
        to autocast with float32 weights (autocast rounds them to ``dtype`` anyway; LayerNorms stay
        float32). Not for training (no float32 master weights); call it before the autocast region.
        """
        for module in self.modules():
            if isinstance(module, nn.Linear | SubMConv3d):
                module.to(dtype)
        return self

    @property
    def out_channels(self) -> int:
        """Width of ``forward``'s output features."""
        cfg = self.config
        return cfg.enc_channels[-1] if cfg.enc_mode else cfg.dec_channels[0]

    def make_point(
        self, coord: Tensor, feat: Tensor, offset: Tensor, grid_size: float, grid_coord: Tensor | None = None
    ) -> Point:
        """Validated :class:`Point` from packed arrays (coord (N, 3) m, feat (N, C), offset (B,))."""
        return Point.from_batch(coord, feat, offset, grid_size, grid_coord=grid_coord)

    def embed(self, point: Point) -> Point:
        """Embedding stem + first serialization (orders shuffled in training if configured)."""
        if point.feat.shape[1] != self.config.in_channels:
            raise ValueError(
                f"feat has {point.feat.shape[1]} channels but the model expects in_channels="
                f"{self.config.in_channels}; fix the feature layout or PTv3Config.in_channels"
            )
        feat = self.embedding(point.feat, point.mask)
        shuffle = self.config.shuffle_orders and self.training
        return point.with_feat(feat).serialize(self.config.order, self.config.depth_mode, shuffle=shuffle)

    # Hooks of forward_embedded: the plain network carries nothing (``carry`` stays None).
    def run_block(self, block: Block, point: Point, carry: Any) -> tuple[Point, Any]:
        """Run one block on ``point`` (and the subclass's ``carry``)."""
        return block(point), carry

    def pool_carry(self, stage: nn.ModuleDict, carry: Any) -> Any:
        """``carry`` across the stage's ``down`` (GridPooling)."""
        return carry

    def unpool_carry(self, stage: nn.ModuleDict, carry: Any, skip: Any) -> Any:
        """``carry`` across the stage's ``up`` (GridUnpooling); ``skip`` is the carry that entered
        the matching encoder stage's pooling."""
        return carry

    def _encoder_stage(self, stage: nn.ModuleDict, point: Point, carry: Any, skips: list[Any]) -> tuple[Point, Any]:
        if "down" in stage:
            skips.append(carry)
            point = stage["down"](point)
            carry = self.pool_carry(stage, carry)
        for block in _blocks(stage):
            point, carry = self.run_block(block, point, carry)
        return point, carry

    def forward_embedded(self, point: Point, carry: Any = None) -> tuple[Point, Any]:
        """Encoder (+ U-Net decoder) on an embedded, serialized point (from :meth:`embed`), threading
        ``carry`` through the hooks; returns the output point and the final carry."""
        skips: list[Any] = []
        for stage in self.enc.values():
            point, carry = self._encoder_stage(stage, point, carry, skips)
        for stage in (self.dec or {}).values():
            point = stage["up"](point)
            carry = self.unpool_carry(stage, carry, skips.pop())
            for block in _blocks(stage):
                point, carry = self.run_block(block, point, carry)
        return point, carry

    def iter_encoder(self, point: Point) -> Iterator[Point]:
        """Yield the point after each encoder stage (input: an embedded, serialized point)."""
        for stage in self.enc.values():
            point, _ = self._encoder_stage(stage, point, None, [])
            yield point

    def forward(self, point: Point) -> Point:
        """``point`` (validated, e.g. from :meth:`make_point`) -> output :class:`Point`."""
        return self.forward_embedded(self.embed(point))[0]

    def forward_stages(
        self,
        coord: Tensor,
        feat: Tensor,
        offset: Tensor,
        grid_size: float,
        grid_coord: Tensor | None = None,
    ) -> list[StageOutput]:
        """Run the encoder and return one :class:`StageOutput` per encoder stage.

        Args:
            coord: (N, 3) float32 metres; feat: (N, in_channels); offset: (B,) int64 cumulative counts;
            grid_size: voxel edge in metres; grid_coord: optional (N, 3) int64 (default
            ``floor(coord / grid_size) - per-sample min``).
        """
        point = self.embed(self.make_point(coord, feat, offset, grid_size, grid_coord))
        return [
            StageOutput(feat=p.feat, coord=p.coord, grid_coord=p.grid_coord, offset=p.offset, batch=p.batch,
                        point=p)
            for p in self.iter_encoder(point)
        ]
