"""EO1 / EO1+Point monolithic baselines' configuration (torch-free): ``EO1Config``.

The Qwen2.5-VL language model itself carries the noised action tokens (paper Table III,
"Monolithic VLA"); ``use_points=True`` injects the last PTv3 encoder stage's tokens into it.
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

__all__ = ["EO1Config"]

_ATTENTION = ("causal", "bidirectional")


@register_policy_config
@dataclass
class EO1Config(PolicyConfig):
    """EO1 (``use_points=False``) and EO1+Point (``use_points=True``).

    Sequence through the trainable Qwen2.5-VL language model, per sample::

        [chat prompt: system, user, image tokens (frozen ViT), instruction, assistant turn;
         1 state token (Linear(state)); (EO1+Point) the last PTv3 encoder stage's points, projected;
         H noised action tokens (MLP of [Linear(x_τ); sinusoid(τ)])]

    trained with flow matching on the action tokens' outputs (``Linear(D, A)``).

    Attributes:
        vlm: the Qwen2.5-VL (``vlm.freeze`` must be False: the LLM is fine-tuned; the vision tower
            is always frozen). Use the full LLM (``vlm.select_layer=None``).
        use_points: EO1+Point: last-stage PTv3 tokens (MLP-projected) between state and actions.
        ptv3 / pretrained_ptv3_path: the point encoder of EO1+Point (encoder stages only).
        action_attention: how action tokens attend to each other. ``causal`` (default) follows EO-1's
            released code, where the noised action tokens sit in the LLM's ordinary causal sequence
            (each action token sees the whole prefix and the action tokens before it; the prefix
            never sees actions); ``bidirectional`` lets every action token see the whole chunk
            (π0-style), the prefix stays causal either way.
        vision_dtype: dtype of the frozen vision tower, ``None`` = ``vlm.dtype``. ``"bfloat16"`` is
            safe (no optimiser state) and halves its memory next to float32 LLM master weights.
        num_inference_steps: Euler steps of the flow at inference.
        timestep_beta: training flow time τ ~ Beta(a, b), τ = 1 is data (EO-1 / GR00T: 1.5, 1.0).
        noise_seed: seed of the inference noise (``None`` = the global generator).
        gradient_checkpointing: recompute each LLM decoder layer in backward.
    """

    policy_type: ClassVar[str] = "eo1"

    use_points: bool = False
    ptv3: PTv3Config | None = None
    pretrained_ptv3_path: str | None = None
    action_attention: Literal["causal", "bidirectional"] = "causal"
    vision_dtype: Literal["bfloat16", "float32"] | None = None
    num_inference_steps: int = 10
    timestep_beta: tuple[float, float] = (1.5, 1.0)
    noise_seed: int | None = 0
    gradient_checkpointing: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        check_pos_int(self, "num_inference_steps")
        if self.vlm is None:
            raise ValueError("EO1 runs inside the Qwen2.5-VL: set vlm (e.g. VLMConfig(model_path='tiny', freeze=False))")
        if self.vlm.freeze:
            raise ValueError(
                "EO1 fine-tunes the LLM (its vision tower stays frozen): set vlm.freeze=False, got vlm.freeze=True"
            )
        if self.vlm_token_dim:
            raise ValueError(
                f"EO1 cannot use precomputed vlm_tokens (its LLM is trained); set vlm_token_dim=0, got {self.vlm_token_dim}"
            )
        if not isinstance(self.use_points, bool):
            raise ValueError(f"use_points must be True (EO1+Point) or False (EO1), got {self.use_points!r}")
        if self.action_attention not in _ATTENTION:
            raise ValueError(f"action_attention must be one of {_ATTENTION}, got {self.action_attention!r}")
        if self.vision_dtype not in (None, "bfloat16", "float32"):
            raise ValueError(f"vision_dtype must be None, 'bfloat16' or 'float32', got {self.vision_dtype!r}")
        self.ptv3 = encoder_only_ptv3(self.ptv3, self.point_cloud, self.use_points)
        self.timestep_beta = check_timestep_beta(self.timestep_beta)

    @property
    def uses_points(self) -> bool:
        return self.use_points

    @classmethod
    def tiny(cls, **kw: Any) -> EO1Config:
        """A tiny EO1 for tests: the offline tiny Qwen2.5-VL (float32, trainable LLM), tiny PTv3 for points."""
        from pointact.vlm.config import VLMConfig

        base: dict[str, Any] = {"chunk_size": 4, "n_action_steps": 2, "num_inference_steps": 4,
                                "vlm": VLMConfig(model_path="tiny", image_size=56, dtype="float32", freeze=False)}
        if kw.get("use_points", False) and "ptv3" not in kw:
            from pointact.policy._tiny import tiny_ptv3_config

            base["ptv3"] = tiny_ptv3_config()
        return cls(**{**base, **kw})
