"""GR00T(arch) baselines' configuration (torch-free): ``Gr00tConfig``.

A DiT flow-matching action expert, with the point encoder of the ablations optional
(``use_points``: none / last_stage / multiscale).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from pointact.policy.config import (
    PolicyConfig,
    check_pos_int,
    check_timestep_beta,
    encoder_only_ptv3,
    register_policy_config,
)
from pointact.ptv3.config import PTv3Config

__all__ = ["Gr00tConfig"]


@register_policy_config
@dataclass
class Gr00tConfig(PolicyConfig):
    """GR00T(arch) baselines: a DiT action expert trained with flow matching.

    Attributes:
        d_model / n_layers / n_heads / mlp_ratio: the DiT.
        use_points: ``none`` (GR00T(arch)), ``last_stage`` (GR00T(arch)+Point: last PTv3 stage's
            tokens appended to the cross-attention context) or ``multiscale`` (``multiscale_k``
            tokens sampled per encoder stage, one MLP per stage, concatenated to the context).
        multiscale_k: tokens per stage for ``multiscale`` (the paper: 64 / 128).
        ptv3 / pretrained_ptv3_path: the point encoder when ``use_points != "none"``.
        num_inference_steps: Euler steps of the flow at inference.
        timestep_beta: the training flow time τ ~ Beta(a, b) (GR00T: 1.5, 1.0), τ=1 is data.
        noise_seed: seed of the inference noise (``None`` = the global generator).
    """

    policy_type: ClassVar[str] = "gr00t"

    d_model: int = 512
    n_layers: int = 8
    n_heads: int = 8
    mlp_ratio: float = 4.0
    use_points: Literal["none", "last_stage", "multiscale"] = "none"
    multiscale_k: int = 64
    ptv3: PTv3Config | None = None
    pretrained_ptv3_path: str | None = None
    num_inference_steps: int = 10
    timestep_beta: tuple[float, float] = (1.5, 1.0)
    noise_seed: int | None = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_pos_int(self, "d_model", "n_layers", "n_heads", "multiscale_k", "num_inference_steps")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if self.use_points not in ("none", "last_stage", "multiscale"):
            raise ValueError(f"use_points must be 'none', 'last_stage' or 'multiscale', got {self.use_points!r}")
        self.ptv3 = encoder_only_ptv3(self.ptv3, self.point_cloud, self.use_points != "none")
        self.timestep_beta = check_timestep_beta(self.timestep_beta)

    @property
    def uses_points(self) -> bool:
        return self.use_points != "none"

    @classmethod
    def tiny(cls, **kw: Any) -> Gr00tConfig:
        """A tiny DiT for tests (with a tiny PTv3 when points are used)."""
        base: dict[str, Any] = {"d_model": 32, "n_layers": 2, "n_heads": 2, "vlm_proj_dim": 32,
                                "chunk_size": 4, "n_action_steps": 2, "multiscale_k": 8, "num_inference_steps": 4}
        if kw.get("use_points", "none") != "none" and "ptv3" not in kw:
            from pointact.policy._tiny import tiny_ptv3_config

            base["ptv3"] = tiny_ptv3_config()
        return cls(**{**base, **kw})
