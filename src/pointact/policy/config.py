"""The policy configuration base, shared by every policy: ``PolicyConfig``, the registry, JSON.

``PolicyConfig`` holds what every policy needs (chunking, state/action sizes, normalisation, the
VLM and the point-cloud recipe, so a checkpoint is self-contained). Each policy's own config lives
in its folder (``pointact/configuration_pointact.py``, ``gr00t/configuration_gr00t.py``) and
registers itself with ``@register_policy_config``; ``pointact.policy`` imports them all, so the
registry is complete whenever this module is importable.

The nested configs of other rooms (``PTv3Config``, ``VLMConfig``, ``PointCloudConfig``) are imported
directly: their modules are torch-free, like this one.

JSON (:mod:`pointact.config_io`): ``PolicyConfig`` is a config family tagged by ``policy_type``;
``cfg.to_dict()`` writes the tag, ``policy_config_from_dict(d)`` dispatches on it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from pointact.config_io import JsonConfig, as_config, from_dict, register_family
from pointact.geometry.pointcloud import PointCloudConfig
from pointact.ptv3.config import PTv3Config
from pointact.registry import Registry
from pointact.vlm.config import VLMConfig

__all__ = [
    "POLICY_CONFIGS",
    "PolicyConfig",
    "check_pos_int",
    "check_timestep_beta",
    "encoder_only_ptv3",
    "policy_config_from_dict",
    "register_policy_config",
]

NormMode = Literal["mean_std", "quantile", "identity"]
_NORM_MODES = ("mean_std", "quantile", "identity")

# Nested sections a caller may pass as plain dicts (rebuilt in __post_init__).
_NESTED: dict[str, type] = {"ptv3": PTv3Config, "vlm": VLMConfig, "point_cloud": PointCloudConfig}


def check_pos_int(obj: Any, *names: str) -> None:
    """Raise ``ValueError`` naming the field unless every ``obj.<name>`` is an int >= 1 (not a bool)."""
    for n in names:
        v = getattr(obj, n)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{type(obj).__name__}.{n} must be a positive int, got {v!r}")


def encoder_only_ptv3(ptv3: Any, point_cloud: Any, uses_points: bool) -> Any:
    """The point encoder of a baseline that reads encoder stages only (``enc_mode``: no decoder built).

    ``ptv3=None`` with ``uses_points`` gives PTv3-L with ``in_channels`` of the cloud recipe (6 without one).
    """
    if uses_points and ptv3 is None:
        in_ch = point_cloud.in_channels if point_cloud is not None else 6
        ptv3 = PTv3Config.large(in_channels=in_ch)
    if ptv3 is not None and not ptv3.enc_mode:
        ptv3 = dataclasses.replace(ptv3, enc_mode=True)
    return ptv3


def check_timestep_beta(beta: Any) -> tuple[float, float]:
    """The flow-matching time distribution's Beta(a, b) parameters as floats; ``ValueError`` unless two positive numbers."""
    if len(beta) != 2 or min(beta) <= 0:
        raise ValueError(f"timestep_beta must be two positive numbers (a, b), got {beta!r}")
    return tuple(float(v) for v in beta)


# ----------------------------------------------------------------------------- configs


@dataclass
class PolicyConfig(JsonConfig):
    """Fields shared by all policies.

    Attributes:
        chunk_size: H, actions predicted per call.
        n_action_steps: actions executed from a chunk before replanning (``InferencePolicy.select_action``).
        state_dim / action_dim: S and A in robot units.
        state_norm / action_norm: ``mean_std`` | ``quantile`` | ``identity`` (see ``Normalizer``).
        feat_norm: the same for the per-point input features ``feat`` (point policies; statistics
            from sampled training clouds). ``identity`` keeps the raw features, as pretrained PTv3
            weights expect; ``mean_std`` puts metre-scale offsets and [0, 1] colours on one scale,
            which a briefly trained model from scratch needs.
        vlm: the frozen VLM backbone; ``None`` = the batch always carries ``vlm_tokens``.
        vlm_token_dim: width of precomputed ``vlm_tokens``; 0 = the backbone's hidden size.
        vlm_proj_dim: the VLM tokens are projected to this width (the context of cross-attention).
        point_cloud: the point-cloud recipe of the data pipeline, stored for self-contained checkpoints.
        grid_size_m: voxel size of the PTv3 grid coordinates (metres).
        dropout: dropout of the expert's attention/FFN outputs (training only).
        validate_inputs: check batches and raise clear errors (one host sync per call).
    """

    policy_type: ClassVar[str] = ""

    chunk_size: int = 16
    n_action_steps: int = 8
    state_dim: int = 8
    action_dim: int = 7
    state_norm: NormMode = "mean_std"
    action_norm: NormMode = "mean_std"
    feat_norm: NormMode = "identity"
    vlm: VLMConfig | None = field(default_factory=VLMConfig)
    vlm_token_dim: int = 0
    vlm_proj_dim: int = 512
    point_cloud: PointCloudConfig | None = field(default_factory=PointCloudConfig)
    grid_size_m: float = 0.01
    dropout: float = 0.0
    validate_inputs: bool = True

    def __post_init__(self) -> None:
        check_pos_int(self, "chunk_size", "n_action_steps", "state_dim", "action_dim", "vlm_proj_dim")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be <= chunk_size ({self.chunk_size}); "
                "lower n_action_steps or raise chunk_size"
            )
        for n in ("state_norm", "action_norm", "feat_norm"):
            if getattr(self, n) not in _NORM_MODES:
                raise ValueError(f"{n} must be one of {_NORM_MODES}, got {getattr(self, n)!r}")
        if isinstance(self.vlm_token_dim, bool) or not isinstance(self.vlm_token_dim, int) or self.vlm_token_dim < 0:
            raise ValueError(f"vlm_token_dim must be an int >= 0 (0 = backbone hidden size), got {self.vlm_token_dim!r}")
        if self.vlm is None and self.vlm_token_dim == 0:
            raise ValueError("vlm is None (precomputed vlm_tokens only): set vlm_token_dim to their width")
        for name, cls in _NESTED.items():
            if isinstance(getattr(self, name, None), dict):
                setattr(self, name, as_config(cls, getattr(self, name), name))
        ptv3, pc = getattr(self, "ptv3", None), self.point_cloud
        if ptv3 is not None and pc is not None and pc.in_channels != ptv3.in_channels:
            raise ValueError(
                f"point_cloud.features={pc.features!r} gives {pc.in_channels} feature columns but "
                f"ptv3.in_channels={ptv3.in_channels}; make them agree (e.g. features='xyz_rgb_normal' for 9)"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not self.grid_size_m > 0:
            raise ValueError(f"grid_size_m must be > 0 metres, got {self.grid_size_m}")

    @property
    def uses_points(self) -> bool:
        return True


#: policy_type -> config class; the tag of the ``PolicyConfig`` config family (:mod:`pointact.config_io`).
POLICY_CONFIGS: Registry[type[PolicyConfig]] = Registry(
    "policy_type", hint="a policy of another package registers when imported: set POINTACT_PLUGINS=<its module> "
    "(docs/extending.md)")
register_family(PolicyConfig, "policy_type", POLICY_CONFIGS)


def register_policy_config(cls: type[PolicyConfig]) -> type[PolicyConfig]:
    """Register a config class under its ``policy_type`` (used by JSON loading and ``make_policy``)."""
    if not cls.policy_type:
        raise ValueError(f"{cls.__name__}.policy_type is empty; set a ClassVar name")
    return POLICY_CONFIGS.register(cls.policy_type, cls)


def policy_config_from_dict(d: dict[str, Any]) -> PolicyConfig:
    """Build the config named by ``d["policy_type"]`` (an unknown type lists the nearest registered ones)."""
    return from_dict(PolicyConfig, d)
