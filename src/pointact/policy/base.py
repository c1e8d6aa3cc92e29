"""The policy base class: batch validation, VLM context, normalisation, save/load;
and ``load_ptv3_into``, which initialises any policy's point path from a PTv3 checkpoint.

Checkpoint directory (``save_pretrained``): ``config.json`` (the policy config with its
``policy_type``, the VLM config and the point-cloud recipe) and ``model.safetensors`` (all
trainable weights and the ``Normalizer`` buffers). A *frozen* VLM is not written: it is rebuilt
from ``config.vlm`` (its local weights directory, or the deterministic tiny build) on load, so
checkpoints stay small; an unfrozen VLM is trained, hence saved with the rest.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from pointact.policy.config import PolicyConfig, policy_config_from_dict
from pointact.policy.normalize import Normalizer, NormStats
from pointact.ptv3 import offset_to_batch
from pointact.registry import UnknownNameError

__all__ = ["VLM_PREFIX", "Policy", "PolicyContext", "load_ptv3_into", "read_checkpoint_weights"]

logger = logging.getLogger(__name__)

#: state-dict prefix of the VLM backbone inside a policy.
VLM_PREFIX = "vlm_backbone."
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


class PolicyContext:
    """Per-call tensors shared by a policy's forward and predict paths.

    ``vlm (B, L, vlm_proj_dim)``, ``vlm_mask (B, L)`` bool (True = real token); ``state (B, S)``
    normalised; for point policies ``coord (N, 3)``, ``feat (N, C)``, ``offset (B,)``, ``batch (N,)``.
    """

    def __init__(self, **kw: Any):
        self.__dict__.update(kw)


class _Predictor(nn.Module):
    """``forward(batch)`` = the normalised prediction of ``policy`` (a root for ``functional_call``)."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, Any]) -> torch.Tensor:
        return self.policy.predict_normalized(self.policy.build_context(batch))


class Policy(nn.Module):
    """Base of every policy (LeRobot-style API).

    Subclasses implement ``compute_loss(ctx, action_n, valid) -> (loss, metrics)`` and
    ``predict_normalized(ctx) -> (B, H, A)`` (normalised action units, or robot units for heads
    that set ``predicts_robot_units``).
    """

    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig
    predicts_robot_units: bool = False
    #: Under a low-precision autocast (e.g. ``torch.autocast("cpu", dtype=torch.bfloat16)``),
    #: ``predict_action_chunk`` runs with a cached low-precision copy of every Linear / SubMConv3d
    #: weight instead of letting autocast re-cast the float32 weights on every call (identical
    #: outputs; the float32 parameters are untouched, training never uses the copy). Costs one
    #: extra half-size copy of those weights while cached; set False to save that memory.
    low_precision_weight_cache: bool = True
    #: the frozen-VLM feature cache of training batches (``attach_vlm_feature_cache``); None = encode every call
    _vlm_feature_cache: Any = None

    def __init__(self, config: PolicyConfig):
        super().__init__()
        if not isinstance(config, self.config_class):
            raise ValueError(f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(config).__name__}")
        self.config = config
        self.state_normalizer = Normalizer(config.state_dim, config.state_norm)
        self.action_normalizer = Normalizer(config.action_dim, config.action_norm)
        # only registered when used, so checkpoints without it keep their exact key set
        self.feat_normalizer = None
        if config.feat_norm != "identity" and config.uses_points:
            self.feat_normalizer = Normalizer(self._feat_channels(config), config.feat_norm)
        self.vlm_backbone = None
        token_dim = config.vlm_token_dim
        if config.vlm is not None:
            from pointact.vlm import build_vlm_backbone

            self.vlm_backbone = build_vlm_backbone(config.vlm)
            token_dim = token_dim or int(self.vlm_backbone.hidden_size)
        self.vlm_token_dim = token_dim
        self.vlm_proj = nn.Sequential(nn.LayerNorm(token_dim), nn.Linear(token_dim, config.vlm_proj_dim))

    # ------------------------------------------------------------------------------ properties
    @property
    def vlm_frozen(self) -> bool:
        return self.vlm_backbone is not None and bool(getattr(self.config.vlm, "freeze", True))

    @property
    def device(self) -> torch.device:
        return self.vlm_proj[1].weight.device

    @staticmethod
    def _feat_channels(config: PolicyConfig) -> int:
        ptv3, pc = getattr(config, "ptv3", None), config.point_cloud
        if ptv3 is not None:
            return int(ptv3.in_channels)
        if pc is not None:
            return int(pc.in_channels)
        raise ValueError("feat_norm needs the feature width: set point_cloud (or ptv3) in the policy config")

    @property
    def uses_feat_stats(self) -> bool:
        """Whether :meth:`set_norm_stats` expects ``feat`` statistics (``config.feat_norm != identity``)."""
        return self.feat_normalizer is not None

    def set_norm_stats(self, stats: dict[str, NormStats]) -> None:
        """Set the ``state`` / ``action`` (and, with ``feat_norm``, ``feat``) statistics (``compute_norm_stats``)."""
        unknown = sorted(set(stats) - {"state", "action", "feat"})
        if unknown:
            raise ValueError(f"set_norm_stats takes keys 'state', 'action' and 'feat', got unknown {unknown}")
        if "state" in stats:
            self.state_normalizer.set_stats(stats["state"])
        if "action" in stats:
            self.action_normalizer.set_stats(stats["action"])
        if "feat" in stats:
            if self.feat_normalizer is None:
                raise ValueError("got 'feat' statistics but config.feat_norm is 'identity'; drop them or set feat_norm")
            self.feat_normalizer.set_stats(stats["feat"])

    def gradient_checkpointing_enable(self) -> None:
        """Recompute the expert's blocks in backward (less activation memory, more compute)."""
        raise ValueError(f"{type(self).__name__} does not support gradient checkpointing")

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def num_parameters(self, trainable_only: bool = True) -> int:
        """Parameter count of the policy without a frozen VLM (``trainable_only``) or in total."""
        return sum(p.numel() for p in (self.trainable_parameters() if trainable_only else self.parameters()))

    # ------------------------------------------------------------------------------ validation
    def _validate(self, batch: dict[str, Any], training: bool) -> None:
        cfg = self.config
        if "state" not in batch:
            raise ValueError("batch has no 'state' (B, S); the policy batch contract needs it")
        state = batch["state"]
        if state.dim() != 2 or state.shape[1] != cfg.state_dim:
            raise ValueError(f"state must be (B, {cfg.state_dim}), got {tuple(state.shape)}; check config.state_dim")
        if not torch.isfinite(state).all():
            raise ValueError("state contains NaN or inf; clean the observation before calling the policy")
        n_b = state.shape[0]
        if cfg.uses_points:
            for k in ("coord", "feat", "offset"):
                if k not in batch:
                    raise ValueError(f"batch has no {k!r}; point policies need coord (N,3), feat (N,C), offset (B,)")
            coord, feat, offset = batch["coord"], batch["feat"], batch["offset"]
            if coord.dim() != 2 or coord.shape[1] != 3:
                raise ValueError(f"coord must be (N_total, 3) metres, got {tuple(coord.shape)}")
            if coord.shape[0] == 0:
                raise ValueError("the batch has no points (coord is empty); every sample needs a point cloud")
            if feat.dim() != 2 or feat.shape[0] != coord.shape[0]:
                raise ValueError(f"feat must be (N_total, C) with N_total = {coord.shape[0]} rows, got {tuple(feat.shape)}")
            if offset.dim() != 1 or offset.shape[0] != n_b or offset.dtype not in (torch.int64, torch.int32):
                raise ValueError(f"offset must be int64 (B,) = ({n_b},) cumulative counts, got {offset.dtype} {tuple(offset.shape)}")
            ptv3 = getattr(cfg, "ptv3", None)
            if ptv3 is not None and feat.shape[1] != ptv3.in_channels:
                raise ValueError(
                    f"feat has {feat.shape[1]} columns but ptv3.in_channels={ptv3.in_channels}; "
                    "build the clouds with the checkpoint's point_cloud config"
                )
            counts = torch.diff(offset, prepend=offset.new_zeros(1))
            if (counts <= 0).any():
                raise ValueError(f"every sample needs at least one point; offset {offset.tolist()} has an empty sample")
            if int(offset[-1]) != coord.shape[0]:
                raise ValueError(f"offset[-1] = {int(offset[-1])} must equal the number of coord rows {coord.shape[0]}")
            if not torch.isfinite(coord).all() or not torch.isfinite(feat).all():
                raise ValueError("coord/feat contain NaN or inf; drop invalid depth pixels before building the cloud")
        if "vlm_tokens" in batch:
            tok = batch["vlm_tokens"]
            if tok.dim() != 3 or tok.shape[0] != n_b or tok.shape[2] != self.vlm_token_dim:
                raise ValueError(f"vlm_tokens must be (B={n_b}, L, {self.vlm_token_dim}), got {tuple(tok.shape)}")
            mask = batch.get("vlm_mask")
            if mask is not None and tuple(mask.shape) != tuple(tok.shape[:2]):
                raise ValueError(f"vlm_mask must be (B, L) = {tuple(tok.shape[:2])}, got {tuple(mask.shape)}")
            if mask is not None and not mask.any(1).all():
                raise ValueError("vlm_mask has a sample without any valid token; every sample needs its VLM context")
        elif self.vlm_backbone is None:
            raise ValueError("the policy has no VLM backbone (config.vlm is None): pass vlm_tokens and vlm_mask")
        elif "instruction" not in batch:
            raise ValueError("batch needs 'instruction' (and 'images') for the VLM, or precomputed 'vlm_tokens'")
        if training:
            if "action" not in batch:
                raise ValueError("training batch has no 'action' (B, H, A)")
            act = batch["action"]
            if act.dim() != 3 or act.shape[0] != n_b or act.shape[1] != cfg.chunk_size or act.shape[2] != cfg.action_dim:
                raise ValueError(
                    f"action must be (B={n_b}, H={cfg.chunk_size}, A={cfg.action_dim}), got {tuple(act.shape)}; "
                    "check config.chunk_size / action_dim against the dataset"
                )
            pad = batch.get("action_is_pad")
            if pad is not None and tuple(pad.shape) != tuple(act.shape[:2]):
                raise ValueError(f"action_is_pad must be (B, H) = {tuple(act.shape[:2])}, got {tuple(pad.shape)}")
            if not torch.isfinite(act).all():
                raise ValueError("action contains NaN or inf")

    # ------------------------------------------------------------------------------ context
    def encode_vlm(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected VLM context ``(B, L, vlm_proj_dim)`` and its mask ``(B, L)`` bool."""
        dtype = self.vlm_proj[0].weight.dtype  # the LayerNorm's: Linear weights may be a bf16 inference copy
        if "vlm_tokens" in batch:
            tokens = batch["vlm_tokens"].to(self.device)
            mask = batch.get("vlm_mask")
            mask = torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device) if mask is None else mask
        else:
            images = batch.get("images") or [[] for _ in batch["instruction"]]
            if self.vlm_frozen:
                with torch.no_grad():
                    tokens, mask = self.vlm_backbone.encode(images, list(batch["instruction"]))
            else:
                tokens, mask = self.vlm_backbone.encode(images, list(batch["instruction"]))
        return self.vlm_proj(tokens.to(dtype)), mask.to(device=tokens.device, dtype=torch.bool)

    def build_context(self, batch: dict[str, Any]) -> PolicyContext:
        vlm, vlm_mask = self.encode_vlm(batch)
        dev = self.device
        ctx = PolicyContext(
            vlm=vlm, vlm_mask=vlm_mask.to(dev),
            state=self.state_normalizer.normalize(batch["state"].to(dev, torch.float32)),
        )
        if self.config.uses_points:
            self.add_point_inputs(ctx, batch)
        return ctx

    def add_point_inputs(self, ctx: PolicyContext, batch: dict[str, Any]) -> None:
        """Set ``ctx.coord (N, 3)``, ``ctx.feat (N, C)`` (normalised if configured), ``ctx.offset (B,)``, ``ctx.batch (N,)``."""
        dev = self.device
        ctx.coord = batch["coord"].to(dev, torch.float32)
        ctx.feat = batch["feat"].to(dev, torch.float32)
        if self.feat_normalizer is not None:
            ctx.feat = self.feat_normalizer.normalize(ctx.feat)
        ctx.offset = batch["offset"].to(dev, torch.int64)
        ctx.batch = offset_to_batch(ctx.offset, ctx.coord.shape[0])

    # ------------------------------------------------------------------------------ API
    def compute_loss(
        self, ctx: PolicyContext, action: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        raise NotImplementedError

    def predict_normalized(self, ctx: PolicyContext) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss on a collated batch (see docs/architecture.md for the keys).

        ``action (B, H, A)`` robot units, ``action_is_pad (B, H)`` (optional, False = valid).
        Returns the scalar loss and ``metrics``: each loss term plus ``loss``, as detached 0-dim
        tensors on the policy's device. They are not turned into Python floats here (a host sync
        per step): the trainer averages them on the device and reads them at logging steps only.
        With a feature cache attached (:meth:`attach_vlm_feature_cache`), the frozen VLM's
        features of the batch are read from / written to it.
        """
        if self._vlm_feature_cache is not None and "vlm_tokens" not in batch and "instruction" in batch:
            batch = {**batch, **self._cached_vlm_tokens(batch)}
        if self.config.validate_inputs:
            self._validate(batch, training=True)
        ctx = self.build_context(batch)
        action = batch["action"].to(self.device, torch.float32)
        pad = batch.get("action_is_pad")
        valid = torch.ones(action.shape[:2], dtype=torch.bool, device=action.device) if pad is None else ~pad.to(action.device)
        target = action if self.predicts_robot_units else self.action_normalizer.normalize(action)
        loss, terms = self.compute_loss(ctx, target, valid)
        metrics = {k: v.detach() for k, v in terms.items()}
        metrics["loss"] = loss.detach()
        return loss, metrics

    def attach_vlm_feature_cache(self, root: str | Path) -> None:
        """Read the frozen VLM's features of training batches through a ``VLMFeatureCache`` at ``root``.

        Only :meth:`forward` (the training loss) uses it: each frame is encoded once, later epochs
        read its tokens from disk. Prediction encodes as before. Raises ``ValueError`` unless the
        VLM backbone is frozen (the features of a trained VLM change).
        """
        if self.vlm_backbone is None or not self.vlm_frozen:
            raise ValueError(
                f"vlm_cache_dir needs a policy with a frozen VLM backbone ({type(self).__name__} has "
                f"{'none' if self.vlm_backbone is None else 'a trained one'}); unset --vlm_cache_dir"
            )
        from pointact.vlm import VLMFeatureCache

        self._vlm_feature_cache = VLMFeatureCache(root, self.vlm_backbone)

    def _cached_vlm_tokens(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        """``vlm_tokens (B, L, D)`` float32 and ``vlm_mask (B, L)`` of the batch's frames, from the cache (host).

        Encoded without autocast and gradients, whatever the caller's context: the cached features
        of a frame do not depend on the run's mixed precision.
        """
        with torch.autocast(self.device.type, enabled=False), torch.no_grad():
            tokens, mask = self._vlm_feature_cache.encode(batch.get("images"), list(batch["instruction"]))
        return {"vlm_tokens": tokens, "vlm_mask": mask}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any]) -> torch.Tensor:
        """Action chunk ``(B, H, A)`` float32 in robot units.

        Under a bf16/fp16 autocast in eval mode the matmul weights come from a cached
        low-precision copy (see ``low_precision_weight_cache``): same outputs, no per-call re-cast.
        """
        if self.config.validate_inputs:
            self._validate(batch, training=False)
        weights = self._low_precision_weights()
        if weights is None:
            ctx = self.build_context(batch)
            out = self.predict_normalized(ctx)
        else:
            from torch.func import functional_call

            out = functional_call(_Predictor(self), weights, (batch,), strict=False)
        out = out.float()
        return out if self.predicts_robot_units else self.action_normalizer.unnormalize(out)

    def _low_precision_weights(self) -> dict[str, torch.Tensor] | None:
        """``{"policy.<name>": low-precision copy}`` of the Linear / SubMConv3d parameters, or None.

        None unless ``low_precision_weight_cache``, eval mode and a bf16/fp16 autocast on the
        policy's device. The copy is rebuilt whenever a source parameter changed (its storage or
        its in-place version counter: optimiser steps, ``load_state_dict``); the VLM backbone is
        left alone (it runs in its own dtype).
        """
        dev = self.device.type
        if self.training or not self.low_precision_weight_cache or not torch.is_autocast_enabled(dev):
            return None
        dtype = torch.get_autocast_dtype(dev)
        if dtype not in (torch.bfloat16, torch.float16):
            return None
        from pointact.ptv3.sparse_conv import SubMConv3d

        sources = [
            (f"{name}.{pname}" if name else pname, p)
            for name, module in self.named_modules()
            if isinstance(module, nn.Linear | SubMConv3d) and not name.startswith(VLM_PREFIX.rstrip("."))
            for pname, p in module.named_parameters(recurse=False)
            if p.dtype == torch.float32
        ]
        signature = (dtype, tuple((p.data_ptr(), p._version) for _, p in sources))
        cached = self.__dict__.get("_low_precision_cache")
        if cached is None or cached[0] != signature:
            with torch.no_grad():
                copies = {f"policy.{n}": p.detach().to(dtype) for n, p in sources}
            cached = (signature, copies)
            self.__dict__["_low_precision_cache"] = cached
        return cached[1]

    def clear_low_precision_cache(self) -> None:
        """Drop the cached low-precision inference weights (rebuilt on the next bf16 prediction)."""
        self.__dict__.pop("_low_precision_cache", None)

    def train(self, mode: bool = True) -> Policy:
        if mode:
            self.clear_low_precision_cache()  # training never uses it: free the memory
        return super().train(mode)

    # ------------------------------------------------------------------------------ save / load
    def checkpoint_state_dict(self) -> dict[str, torch.Tensor]:
        """Tensors written by ``save_pretrained``: everything except a frozen VLM."""
        sd = self.state_dict()
        if self.vlm_frozen:
            sd = {k: v for k, v in sd.items() if not k.startswith(VLM_PREFIX)}
        return {k: v.detach().contiguous().cpu() for k, v in sd.items()}

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` + ``model.safetensors`` (self-contained for inference)."""
        from safetensors.torch import save_file

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.config.to_json(d / CONFIG_NAME)
        save_file(self.checkpoint_state_dict(), str(d / WEIGHTS_NAME), metadata={"policy_type": self.config.policy_type})
        return d

    def load_checkpoint_weights(self, directory: str | Path) -> None:
        """Load ``model.safetensors`` of a checkpoint into this policy (same config required).

        Every tensor of the policy must be in the file (a frozen VLM, which is not saved, excepted),
        with its shape, and the file must hold nothing else; ``ValueError`` says what differs.
        """
        sd = read_checkpoint_weights(directory)
        own = self.state_dict()
        missing = [k for k in own if k not in sd and not (self.vlm_frozen and k.startswith(VLM_PREFIX))]
        unexpected = [k for k in sd if k not in own]
        wrong = [f"{k}: checkpoint {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
                 for k in sd if k in own and sd[k].shape != own[k].shape]
        if missing or unexpected or wrong:
            raise ValueError(
                f"checkpoint {directory} does not match this {type(self).__name__} config "
                f"(missing {len(missing)}: {missing[:5]}, unexpected {len(unexpected)}: {unexpected[:5]}, "
                f"wrong shapes {len(wrong)}: {wrong[:5]}); build the policy from the checkpoint's own "
                "config.json (load_policy(dir)) instead"
            )
        self.load_state_dict(sd, strict=False)

    @classmethod
    def from_pretrained(cls, directory: str | Path, config: PolicyConfig | None = None) -> Policy:
        """Rebuild a policy from ``save_pretrained`` output.

        ``config`` overrides the stored config (it must describe the same architecture; a mismatch
        raises ``ValueError``). Called on ``Policy`` itself, dispatches on ``policy_type``.
        """
        d = Path(directory)
        if not (d / CONFIG_NAME).is_file():
            raise ValueError(f"no {CONFIG_NAME} in {d}; is it a save_pretrained directory?")
        if config is None:
            config = _read_config(d / CONFIG_NAME)
        from pointact.policy.factory import make_policy

        policy = make_policy(config)
        if cls is not Policy and not isinstance(policy, cls):
            raise ValueError(f"{d} holds a {type(policy).__name__}, not a {cls.__name__}; use load_policy(dir)")
        policy.load_checkpoint_weights(d)
        policy.eval()
        logger.info("loaded %s from %s", type(policy).__name__, d)
        return policy


def read_checkpoint_weights(directory: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint's ``model.safetensors`` (on CPU): the one reader of policy weights.

    Raises ``ValueError`` naming the file when it is absent, truncated or not a safetensors file.
    """
    from safetensors.torch import load_file

    path = Path(directory) / WEIGHTS_NAME
    if not path.is_file():
        raise ValueError(f"no {WEIGHTS_NAME} in {directory}; is it a save_pretrained directory?")
    try:
        return load_file(str(path))
    except Exception as err:  # safetensors raises SafetensorError / OSError for truncated or foreign files
        raise ValueError(
            f"checkpoint weights {path} cannot be read ({type(err).__name__}: {err}); the file is truncated "
            "or corrupt: copy the checkpoint again, or load another one (e.g. an earlier step_* directory)"
        ) from err


def _read_config(path: Path) -> PolicyConfig:
    """The policy config stored in ``path`` (a checkpoint's ``config.json``); errors name the file."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(
            f"checkpoint config {path} cannot be read ({type(err).__name__}: {err}); the file is truncated or "
            "corrupt: copy the checkpoint again, or load another one (e.g. an earlier step_* directory)"
        ) from err
    if not isinstance(data, dict):
        raise ValueError(f"checkpoint config {path} must hold a JSON object, got {type(data).__name__}")
    try:
        return policy_config_from_dict(data)
    except UnknownNameError as err:  # a policy of another package that is not imported here
        raise ValueError(f"checkpoint config {path}: {err}") from err
    except (TypeError, KeyError, ValueError) as err:
        raise ValueError(
            f"checkpoint config {path} does not describe a valid policy ({type(err).__name__}: {err}); it was "
            "written by another pointact version or edited by hand"
        ) from err


def load_ptv3_into(module: nn.Module, path: str | Path) -> dict[str, list[str]]:
    """Initialise the point path of ``module`` from a PTv3 checkpoint (``pointact.ptv3.load_pretrained``).

    Keys that exist in both with equal shapes are copied; returns (and logs) which were
    ``loaded``, which of the module's were ``missing`` (the action parts, a decoder absent from
    an encoder-only release), ``unexpected`` checkpoint keys and ``wrong_shape`` ones.
    """
    from pointact.ptv3 import load_pretrained

    loaded_model = load_pretrained(path)
    if isinstance(loaded_model, tuple):
        loaded_model = loaded_model[0]
    src = loaded_model.state_dict() if isinstance(loaded_model, nn.Module) else dict(loaded_model)
    own = module.state_dict()
    take = {k: v for k, v in src.items() if k in own and own[k].shape == v.shape}
    report = {
        "loaded": sorted(take),
        "missing": sorted(k for k in own if k not in take),
        "unexpected": sorted(k for k in src if k not in own),
        "wrong_shape": sorted(k for k in src if k in own and own[k].shape != src[k].shape),
    }
    if not take:
        raise ValueError(
            f"no tensor of the PTv3 checkpoint {path} matches the point path (unexpected keys e.g. "
            f"{report['unexpected'][:3]}); check that its config matches config.ptv3"
        )
    module.load_state_dict(take, strict=False)
    logger.info(
        "PTv3 checkpoint %s: loaded %d tensors, %d left at init (action parts / absent), %d unexpected, %d wrong shape",
        path, len(report["loaded"]), len(report["missing"]), len(report["unexpected"]), len(report["wrong_shape"]),
    )
    return report
