"""Torch-free configuration of the Point Transformer V3 (Sonata/Concerto "v3m2") network.

Field names follow the reference constructor (``PointTransformerV3(in_channels=..., enc_channels=...)``)
so a release ``config`` dict or a fixture's ``config.json`` maps onto :class:`PTv3Config` one to one;
``depth_mode`` is ours (see :func:`pointact.ptv3.serialization.serialize`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from pointact.config_io import JsonConfig, from_dict

logger = logging.getLogger(__name__)

VALID_ORDERS: tuple[str, ...] = ("z", "z-trans", "hilbert", "hilbert-trans")
DepthMode = Literal["per_sample", "batch_global"]

# Reference constructor arguments that have no effect here (kernels are chosen automatically;
# every stage is always traceable) but are accepted so release configs load unchanged.
_IGNORED_REFERENCE_KEYS = frozenset({"enable_flash", "traceable", "type", "cls_mode"})


def _as_int_tuple(name: str, value: Any) -> tuple[int, ...]:
    if isinstance(value, int):
        return (value,)
    try:
        out = tuple(int(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a sequence of ints, got {value!r}") from exc
    return out


@dataclass
class PTv3Config(JsonConfig):
    """Architecture of :class:`pointact.ptv3.PointTransformerV3`.

    Stage ``s`` of the encoder has ``enc_depths[s]`` blocks of width ``enc_channels[s]`` with
    ``enc_num_head[s]`` heads and attention windows of ``enc_patch_size[s]`` points; stage ``s > 0``
    starts with a GridPooling of stride ``stride[s - 1]``. With ``enc_mode=False`` a U-Net decoder
    (``dec_*``, one entry per encoder stage except the last) brings features back to the input points.
    Block ``i`` of a stage uses serialization order ``order[i % len(order)]``.

    ``depth_mode`` picks how the space-filling-curve depth is chosen: ``"per_sample"`` (default,
    batch-invariant) or ``"batch_global"`` (reference-exact: one depth for the whole batch).
    Defaults are the reference (Sonata) defaults except ``order`` (all four curves) and ``drop_path``.
    """

    __config_ignored_keys__: ClassVar[tuple[str, ...]] = tuple(sorted(_IGNORED_REFERENCE_KEYS))

    in_channels: int = 6
    order: tuple[str, ...] = VALID_ORDERS
    stride: tuple[int, ...] = (2, 2, 2, 2)
    enc_depths: tuple[int, ...] = (3, 3, 3, 12, 3)
    enc_channels: tuple[int, ...] = (48, 96, 192, 384, 512)
    enc_num_head: tuple[int, ...] = (3, 6, 12, 24, 32)
    enc_patch_size: tuple[int, ...] = (1024, 1024, 1024, 1024, 1024)
    dec_depths: tuple[int, ...] = (3, 3, 3, 3)
    dec_channels: tuple[int, ...] = (96, 96, 192, 384)
    dec_num_head: tuple[int, ...] = (6, 6, 12, 32)
    dec_patch_size: tuple[int, ...] = (1024, 1024, 1024, 1024)
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    qk_scale: float | None = None
    attn_drop: float = 0.0
    proj_drop: float = 0.0
    drop_path: float = 0.0
    layer_scale: float | None = None
    pre_norm: bool = True
    shuffle_orders: bool = True
    enable_rpe: bool = False
    upcast_attention: bool = False
    upcast_softmax: bool = False
    mask_token: bool = False
    enc_mode: bool = False
    freeze_encoder: bool = False
    depth_mode: DepthMode = "per_sample"

    def __post_init__(self) -> None:
        for name in ("stride", "enc_depths", "enc_channels", "enc_num_head", "enc_patch_size",
                     "dec_depths", "dec_channels", "dec_num_head", "dec_patch_size"):
            setattr(self, name, _as_int_tuple(name, getattr(self, name)))
        if isinstance(self.order, str):
            self.order = (self.order,)
        self.order = tuple(self.order)
        bad = [o for o in self.order if o not in VALID_ORDERS]
        if not self.order or bad:
            raise ValueError(f"order must be a non-empty subset of {VALID_ORDERS}, got {self.order!r}")
        if self.in_channels < 1:
            raise ValueError(f"in_channels must be >= 1, got {self.in_channels}; set it to the feature width")
        n_stages = len(self.enc_depths)
        if n_stages < 1:
            raise ValueError("enc_depths must have at least one stage")
        for name in ("enc_channels", "enc_num_head", "enc_patch_size"):
            if len(getattr(self, name)) != n_stages:
                raise ValueError(
                    f"{name} has {len(getattr(self, name))} entries but enc_depths has {n_stages}; "
                    "give one entry per encoder stage"
                )
        if len(self.stride) != n_stages - 1:
            raise ValueError(
                f"stride must have len(enc_depths) - 1 = {n_stages - 1} entries, got {self.stride!r}"
            )
        if any(s < 1 for s in self.stride):
            raise ValueError(f"stride entries must be >= 1, got {self.stride!r}")
        self._check_widths("enc", self.enc_channels, self.enc_num_head, self.enc_patch_size, self.enc_depths)
        if not self.enc_mode:
            for name in ("dec_depths", "dec_channels", "dec_num_head", "dec_patch_size"):
                if len(getattr(self, name)) != n_stages - 1:
                    raise ValueError(
                        f"{name} must have len(enc_depths) - 1 = {n_stages - 1} entries when "
                        f"enc_mode=False, got {getattr(self, name)!r}; fix it or set enc_mode=True"
                    )
            self._check_widths("dec", self.dec_channels, self.dec_num_head, self.dec_patch_size,
                               self.dec_depths)
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio must be > 0, got {self.mlp_ratio}")
        for name in ("attn_drop", "proj_drop", "drop_path"):
            p = getattr(self, name)
            if not 0.0 <= p < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {p}")
        if self.qk_scale is not None and self.qk_scale <= 0:
            raise ValueError(f"qk_scale must be > 0 or None (head_dim ** -0.5), got {self.qk_scale}")
        if self.layer_scale is not None and self.layer_scale <= 0:
            raise ValueError(f"layer_scale must be > 0 or None, got {self.layer_scale}")
        if self.enable_rpe:
            raise ValueError("enable_rpe=True (relative position encoding) is not supported; set enable_rpe=False")
        if self.depth_mode not in ("per_sample", "batch_global"):
            raise ValueError(f"depth_mode must be 'per_sample' or 'batch_global', got {self.depth_mode!r}")

    @staticmethod
    def _check_widths(prefix: str, channels, heads, patches, depths) -> None:
        for s, (c, h, k, d) in enumerate(zip(channels, heads, patches, depths)):
            if c < 1 or h < 1 or c % h != 0:
                raise ValueError(
                    f"{prefix} stage {s}: channels {c} must be a positive multiple of num_head {h}"
                )
            if k < 1:
                raise ValueError(f"{prefix} stage {s}: patch size must be >= 1, got {k}")
            if d < 0:
                raise ValueError(f"{prefix} stage {s}: depth must be >= 0, got {d}")

    @property
    def num_stages(self) -> int:
        return len(self.enc_depths)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], **overrides: Any) -> PTv3Config:
        """Build from reference constructor arguments (a release ``config`` or a ``config.json``).

        Arguments without effect here (``enable_flash``, ``traceable``) are dropped; unknown keys are
        logged and ignored (:mod:`pointact.config_io`); ``overrides`` win over ``data``.
        """
        return from_dict(cls, {**dict(data), **overrides})

    @classmethod
    def small(cls, **overrides: Any) -> PTv3Config:
        """PTv3 paper default layout (~46M parameters with its decoder)."""
        base = dict(enc_depths=(2, 2, 2, 6, 2), enc_channels=(32, 64, 128, 256, 512),
                    enc_num_head=(2, 4, 8, 16, 32), dec_depths=(2, 2, 2, 2),
                    dec_channels=(64, 64, 128, 256), dec_num_head=(4, 4, 8, 16))
        return cls(**{**base, **overrides})

    @classmethod
    def base(cls, **overrides: Any) -> PTv3Config:
        """Sonata layout (encoder ~108M parameters)."""
        base = dict(enc_depths=(3, 3, 3, 12, 3), enc_channels=(48, 96, 192, 384, 512),
                    enc_num_head=(3, 6, 12, 24, 32), dec_depths=(3, 3, 3, 3),
                    dec_channels=(96, 96, 192, 384), dec_num_head=(6, 6, 12, 32))
        return cls(**{**base, **overrides})

    @classmethod
    def large(cls, **overrides: Any) -> PTv3Config:
        """Concerto-large encoder: 207.67M parameters with ``in_channels=9`` (xyz, rgb, normal)."""
        base = dict(in_channels=9, enc_depths=(3, 3, 3, 12, 3), enc_channels=(64, 128, 256, 512, 768),
                    enc_num_head=(4, 8, 16, 32, 48), enc_mode=True)
        return cls(**{**base, **overrides})
