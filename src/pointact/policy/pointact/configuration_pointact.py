"""PointACT's configuration (torch-free): ``PointACTConfig`` and the keypoint head's ``ClassificationConfig``.

``PointACTConfig`` configures the point-action expert (PTv3 U-Net with action tokens in every
window) and its head; presets ``tiny`` / ``small`` / ``base`` / ``large``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from pointact.config_io import JsonConfig, as_config
from pointact.geometry.pointcloud import PointCloudConfig
from pointact.policy.config import PolicyConfig, check_pos_int, register_policy_config
from pointact.ptv3.config import PTv3Config

__all__ = ["ClassificationConfig", "PointACTConfig"]


@dataclass
class ClassificationConfig(JsonConfig):
    """Point-anchored keypoint classification (docs/architecture.md, "Heads").

    Attributes:
        pos_bins: candidate offsets per point and axis, ``(b - pos_bins/2)·bin_size_m``.
        bin_size_m: spacing of the candidates (metres).
        rot_bins: Euler 'xyz' bins per axis over 360° (72 -> 5°).
        hidden: width of the head MLPs.
    """

    pos_bins: int = 100
    bin_size_m: float = 0.01
    rot_bins: int = 72
    hidden: int = 256

    def __post_init__(self) -> None:
        check_pos_int(self, "pos_bins", "rot_bins", "hidden")
        if self.pos_bins % 2:
            raise ValueError(f"classification.pos_bins must be even (offsets centred on the point), got {self.pos_bins}")
        if not self.bin_size_m > 0:
            raise ValueError(f"classification.bin_size_m must be > 0 metres, got {self.bin_size_m}")


@register_policy_config
@dataclass
class PointACTConfig(PolicyConfig):
    """The PointACT policy: frozen VLM + PTv3 U-Net point-action expert.

    Attributes:
        ptv3: the point path (encoder + decoder layout); the action parts follow its widths.
        head: ``regression`` (chunks, delta actions) or ``classification`` (keyframes, H = 1,
            action ``[xyz, euler xyz, open]``, ``action_dim == 7``).
        loss: ``l2`` or ``l1`` (regression head).
        cross_attn_points: points also cross-attend the VLM tokens after every block. The
            paper's Eq. 5 queries with the action tokens only (``False``: the paper experiments
            of ``pointact.train.experiments``); ``True`` (the default here, as the authors' code
            does) gives the points the VLM context as well, at the cost of a cross-attention over
            every point. A checkpoint's expert is only loadable with the value it was trained with.
        action_mlp_ratio / cross_mlp_ratio: FFN widths of the action branch and cross-attention.
        cross_attn: add the cross-attention block after every point block.
        head_hidden / head_layers: regression MLP.
        classification: the keypoint head's bins.
        pretrained_ptv3_path: PTv3 checkpoint for the point path (action parts start from scratch).
        gradient_checkpointing: recompute each block in backward (memory for compute).
    """

    policy_type: ClassVar[str] = "pointact"

    ptv3: PTv3Config | None = field(default_factory=PTv3Config)
    head: Literal["regression", "classification"] = "regression"
    loss: Literal["l2", "l1"] = "l2"
    cross_attn: bool = True
    cross_attn_points: bool = True
    action_mlp_ratio: float = 2.0
    cross_mlp_ratio: float = 1.0
    head_hidden: int = 256
    head_layers: int = 2
    classification: ClassificationConfig = field(default_factory=ClassificationConfig)
    pretrained_ptv3_path: str | None = None
    gradient_checkpointing: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        self.classification = as_config(ClassificationConfig, self.classification, "classification")
        if self.head not in ("regression", "classification"):
            raise ValueError(f"head must be 'regression' or 'classification', got {self.head!r}")
        if self.loss not in ("l2", "l1"):
            raise ValueError(f"loss must be 'l2' or 'l1', got {self.loss!r}")
        if self.ptv3 is None:
            raise ValueError("PointACT needs a ptv3 config (the point path); e.g. PTv3Config.small()")
        check_pos_int(self, "head_hidden", "head_layers")
        for n in ("action_mlp_ratio", "cross_mlp_ratio"):
            if not getattr(self, n) > 0:
                raise ValueError(f"{n} must be > 0, got {getattr(self, n)}")
        if self.head == "classification":
            if self.action_dim != 7:
                raise ValueError(
                    f"the classification head predicts [xyz, euler xyz, open]: action_dim must be 7, got {self.action_dim}"
                )
            if self.action_norm != "identity":
                raise ValueError("the classification head works in robot units: set action_norm='identity'")

    # -- presets -------------------------------------------------------------------------------
    @classmethod
    def small(cls, **kw: Any) -> PointACTConfig:
        """PTv3-S (PTv3 paper layout) point path: ≈59M parameters for the whole PointACT module
        (with a 2048-wide VLM, e.g. Qwen2.5-VL-3B; printed by ``benchmarks/policy.py``)."""
        return cls(**{"ptv3": PTv3Config.small(), "vlm_proj_dim": 512, "action_mlp_ratio": 1.0,
                      "cross_mlp_ratio": 1.0, **kw})

    @classmethod
    def base(cls, **kw: Any) -> PointACTConfig:
        """PTv3-B (Sonata layout) point path: ≈167M parameters for the whole PointACT module."""
        return cls(**{"ptv3": PTv3Config.base(), "vlm_proj_dim": 512, "action_mlp_ratio": 1.0,
                      "cross_mlp_ratio": 1.0, **kw})

    @classmethod
    def large(cls, **kw: Any) -> PointACTConfig:
        """PTv3-L point path (Concerto-large encoder, 207.67M, + a light U-Net decoder
        (64, 128, 256, 384) x 2 blocks): ≈314M parameters for the whole PointACT module."""
        ptv3 = PTv3Config.large(
            enc_mode=False, dec_channels=(64, 128, 256, 384), dec_depths=(2, 2, 2, 2),
            dec_num_head=(4, 8, 16, 24), dec_patch_size=(1024, 1024, 1024, 1024),
        )
        pc = PointCloudConfig(features="xyz_rgb_normal")
        return cls(**{"ptv3": ptv3, "point_cloud": pc, "vlm_proj_dim": 1024, "action_mlp_ratio": 2.0, "cross_mlp_ratio": 2.0, **kw})

    @classmethod
    def tiny(cls, **kw: Any) -> PointACTConfig:
        """A few-hundred-thousand-parameter model for tests and the CPU demo."""
        from pointact.policy._tiny import tiny_ptv3_config

        base = {"ptv3": tiny_ptv3_config(), "vlm_proj_dim": 32, "head_hidden": 64, "chunk_size": 4, "n_action_steps": 2}
        if kw.get("head") == "classification":
            base.update(chunk_size=1, n_action_steps=1, action_dim=7, action_norm="identity",
                        classification=ClassificationConfig(hidden=64))
        return cls(**{**base, **kw})
