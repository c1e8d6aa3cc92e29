"""Torch-free, validated, JSON-serialisable policy configurations.

``PolicyConfig`` holds what every policy needs (chunking, state/action sizes, normalisation, the
VLM and the point-cloud recipe, so a checkpoint is self-contained). ``PointACTConfig`` configures
the point-action expert (PTv3 U-Net with action tokens in every window); ``Gr00tConfig`` the DiT
flow-matching baselines of the ablations (``use_points``: none / last_stage / multiscale).

The nested configs of other rooms (``PTv3Config``, ``VLMConfig``, ``PointCloudConfig``) are imported
lazily, so this module imports neither torch nor those rooms until a config is built.

JSON: ``cfg.to_dict()`` adds ``policy_type``; ``policy_config_from_dict(d)`` dispatches on it.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

__all__ = [
    "POLICY_CONFIGS",
    "ClassificationConfig",
    "Gr00tConfig",
    "PointACTConfig",
    "PolicyConfig",
    "policy_config_from_dict",
    "register_policy_config",
]

NormMode = Literal["mean_std", "quantile", "identity"]
_NORM_MODES = ("mean_std", "quantile", "identity")

# Field name -> (module, class) of nested configs owned by other rooms (imported lazily).
_NESTED: dict[str, tuple[str, str]] = {
    "ptv3": ("pointact.ptv3", "PTv3Config"),
    "vlm": ("pointact.vlm.config", "VLMConfig"),
    "point_cloud": ("pointact.geometry", "PointCloudConfig"),
}


def _nested_class(name: str) -> type:
    module, cls = _NESTED[name]
    try:
        return getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError) as e:
        raise ImportError(f"{module}.{cls} is needed for the policy config field {name!r}: {e}") from e


def _default(name: str):
    def make():
        return _nested_class(name)()

    return make


def _ptv3_preset(size: str):
    return getattr(_nested_class("ptv3"), size)()


# ----------------------------------------------------------------------------- JSON helpers


def _to_jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _to_jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, tuple | list):
        return [_to_jsonable(v) for v in x]
    if isinstance(x, dict):
        return {k: _to_jsonable(v) for k, v in x.items()}
    return x


def _from_jsonable(tp: Any, value: Any) -> Any:
    """Rebuild ``value`` (parsed JSON) as type ``tp``: nested dataclasses and tuples."""
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            if arg is type(None):
                continue
            if dataclasses.is_dataclass(arg) and isinstance(value, dict):
                return _dataclass_from_dict(arg, value)
        for arg in typing.get_args(tp):
            if typing.get_origin(arg) is tuple and isinstance(value, list):
                return _from_jsonable(arg, value)
        return value
    if dataclasses.is_dataclass(tp) and isinstance(value, dict):
        return _dataclass_from_dict(tp, value)
    if origin is tuple and isinstance(value, list):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_jsonable(args[0], v) for v in value)
        if args and len(args) == len(value):
            return tuple(_from_jsonable(a, v) for a, v in zip(args, value))
        return tuple(value)
    return value


def _dataclass_from_dict(cls: type, d: dict) -> Any:
    if hasattr(cls, "from_dict") and cls not in POLICY_CONFIGS.values():
        return cls.from_dict(d)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no fields {unknown}; the config was written by another version")
    kwargs = {}
    for k, v in d.items():
        if k in _NESTED and isinstance(v, dict):
            kwargs[k] = _dataclass_from_dict(_nested_class(k), v)
        else:
            kwargs[k] = _from_jsonable(hints.get(k, Any), v)
    return cls(**kwargs)


def _check_pos_int(obj: Any, *names: str) -> None:
    for n in names:
        v = getattr(obj, n)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{type(obj).__name__}.{n} must be a positive int, got {v!r}")


# ----------------------------------------------------------------------------- configs


@dataclass
class ClassificationConfig:
    """Point-anchored keypoint classification (DESIGN.md §2).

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
        _check_pos_int(self, "pos_bins", "rot_bins", "hidden")
        if self.pos_bins % 2:
            raise ValueError(f"classification.pos_bins must be even (offsets centred on the point), got {self.pos_bins}")
        if not self.bin_size_m > 0:
            raise ValueError(f"classification.bin_size_m must be > 0 metres, got {self.bin_size_m}")


@dataclass
class PolicyConfig:
    """Fields shared by all policies.

    Attributes:
        chunk_size: H, actions predicted per call.
        n_action_steps: actions executed from a chunk before replanning (``select_action``).
        state_dim / action_dim: S and A in robot units.
        state_norm / action_norm: ``mean_std`` | ``quantile`` | ``identity`` (see ``Normalizer``).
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
    vlm: Any = field(default_factory=_default("vlm"))
    vlm_token_dim: int = 0
    vlm_proj_dim: int = 512
    point_cloud: Any = field(default_factory=_default("point_cloud"))
    grid_size_m: float = 0.01
    dropout: float = 0.0
    validate_inputs: bool = True

    def __post_init__(self) -> None:
        _check_pos_int(self, "chunk_size", "n_action_steps", "state_dim", "action_dim", "vlm_proj_dim")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be <= chunk_size ({self.chunk_size}); "
                "lower n_action_steps or raise chunk_size"
            )
        for n in ("state_norm", "action_norm"):
            if getattr(self, n) not in _NORM_MODES:
                raise ValueError(f"{n} must be one of {_NORM_MODES}, got {getattr(self, n)!r}")
        if isinstance(self.vlm_token_dim, bool) or not isinstance(self.vlm_token_dim, int) or self.vlm_token_dim < 0:
            raise ValueError(f"vlm_token_dim must be an int >= 0 (0 = backbone hidden size), got {self.vlm_token_dim!r}")
        if self.vlm is None and self.vlm_token_dim == 0:
            raise ValueError("vlm is None (precomputed vlm_tokens only): set vlm_token_dim to their width")
        for name in _NESTED:
            v = getattr(self, name, None)
            if isinstance(v, dict):
                setattr(self, name, _dataclass_from_dict(_nested_class(name), v))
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

    # -- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict including ``policy_type``."""
        return {"policy_type": self.policy_type, **_to_jsonable(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyConfig:
        d = dict(d)
        ptype = d.pop("policy_type", cls.policy_type)
        if ptype != cls.policy_type:
            raise ValueError(f"config has policy_type {ptype!r}, not {cls.policy_type!r}; use policy_config_from_dict")
        return _dataclass_from_dict(cls, d)

    def to_json(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True))

    @property
    def uses_points(self) -> bool:
        return True


@dataclass
class PointACTConfig(PolicyConfig):
    """The PointACT policy: frozen VLM + PTv3 U-Net point-action expert.

    Attributes:
        ptv3: the point path (encoder + decoder layout); the action parts follow its widths.
        head: ``regression`` (chunks, delta actions) or ``classification`` (keyframes, H = 1,
            action ``[xyz, euler xyz, open]``, ``action_dim == 7``).
        loss: ``l2`` or ``l1`` (regression head).
        cross_attn_points: points also cross-attend the VLM tokens (the authors' code does).
        action_mlp_ratio / cross_mlp_ratio: FFN widths of the action branch and cross-attention.
        cross_attn: add the cross-attention block after every point block.
        head_hidden / head_layers: regression MLP.
        classification: the keypoint head's bins.
        pretrained_ptv3_path: PTv3 checkpoint for the point path (action parts start from scratch).
        gradient_checkpointing: recompute each block in backward (memory for compute).
    """

    policy_type: ClassVar[str] = "pointact"

    ptv3: Any = field(default_factory=_default("ptv3"))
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
        if isinstance(self.classification, dict):
            self.classification = ClassificationConfig(**self.classification)
        if self.head not in ("regression", "classification"):
            raise ValueError(f"head must be 'regression' or 'classification', got {self.head!r}")
        if self.loss not in ("l2", "l1"):
            raise ValueError(f"loss must be 'l2' or 'l1', got {self.loss!r}")
        if self.ptv3 is None:
            raise ValueError("PointACT needs a ptv3 config (the point path); e.g. PTv3Config.small()")
        _check_pos_int(self, "head_hidden", "head_layers")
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
        return cls(**{"ptv3": _ptv3_preset("small"), "vlm_proj_dim": 512, "action_mlp_ratio": 1.0,
                      "cross_mlp_ratio": 1.0, **kw})

    @classmethod
    def base(cls, **kw: Any) -> PointACTConfig:
        """PTv3-B (Sonata layout) point path: ≈167M parameters for the whole PointACT module."""
        return cls(**{"ptv3": _ptv3_preset("base"), "vlm_proj_dim": 512, "action_mlp_ratio": 1.0,
                      "cross_mlp_ratio": 1.0, **kw})

    @classmethod
    def large(cls, **kw: Any) -> PointACTConfig:
        """PTv3-L point path (Concerto-large encoder, 207.67M, + a light U-Net decoder
        (64, 128, 256, 384) x 2 blocks): ≈314M parameters for the whole PointACT module."""
        ptv3 = _nested_class("ptv3").large(
            enc_mode=False, dec_channels=(64, 128, 256, 384), dec_depths=(2, 2, 2, 2),
            dec_num_head=(4, 8, 16, 24), dec_patch_size=(1024, 1024, 1024, 1024),
        )
        pc = _nested_class("point_cloud")(features="xyz_rgb_normal")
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
    ptv3: Any = None
    pretrained_ptv3_path: str | None = None
    num_inference_steps: int = 10
    timestep_beta: tuple[float, float] = (1.5, 1.0)
    noise_seed: int | None = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_pos_int(self, "d_model", "n_layers", "n_heads", "multiscale_k", "num_inference_steps")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if self.use_points not in ("none", "last_stage", "multiscale"):
            raise ValueError(f"use_points must be 'none', 'last_stage' or 'multiscale', got {self.use_points!r}")
        if self.use_points != "none" and self.ptv3 is None:
            in_ch = self.point_cloud.in_channels if self.point_cloud is not None else 6
            self.ptv3 = _nested_class("ptv3").large(in_channels=in_ch)
        if self.ptv3 is not None and not self.ptv3.enc_mode:
            # the baselines read encoder stages only: build no decoder
            self.ptv3 = dataclasses.replace(self.ptv3, enc_mode=True)
        if len(self.timestep_beta) != 2 or min(self.timestep_beta) <= 0:
            raise ValueError(f"timestep_beta must be two positive numbers (a, b), got {self.timestep_beta!r}")
        self.timestep_beta = tuple(float(v) for v in self.timestep_beta)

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


POLICY_CONFIGS: dict[str, type[PolicyConfig]] = {}


def register_policy_config(cls: type[PolicyConfig]) -> type[PolicyConfig]:
    """Register a config class under its ``policy_type`` (used by JSON loading and ``make_policy``)."""
    if not cls.policy_type:
        raise ValueError(f"{cls.__name__}.policy_type is empty; set a ClassVar name")
    POLICY_CONFIGS[cls.policy_type] = cls
    return cls


register_policy_config(PointACTConfig)
register_policy_config(Gr00tConfig)


def policy_config_from_dict(d: dict[str, Any]) -> PolicyConfig:
    """Build the config named by ``d["policy_type"]``."""
    ptype = d.get("policy_type")
    if ptype not in POLICY_CONFIGS:
        raise ValueError(f"unknown policy_type {ptype!r}; registered: {sorted(POLICY_CONFIGS)}")
    return POLICY_CONFIGS[ptype].from_dict(d)
