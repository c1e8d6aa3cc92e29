"""PointACT (point-action expert + heads), the ablation baselines, save/load.

    from pointact.policy import PointACTConfig, make_policy, load_policy
    policy = make_policy(PointACTConfig.tiny())          # .small() / .base() / .large(): ≈59M / 167M / 314M
    policy.set_norm_stats({"state": stats_s, "action": stats_a})
    loss, metrics = policy(batch)                        # batch: docs/architecture.md "policy batch"
    chunk = policy.predict_action_chunk(batch)           # (B, H, A) robot units
    policy.save_pretrained("ckpt"); policy = load_policy("ckpt")

Acting on raw observations (processor, per-env chunk queue) is ``pointact.data.InferencePolicy``.

Policy types (``policy_type`` in config.json): ``pointact`` (``PointACTConfig``: head
``regression`` | ``classification``; ablations ``vlm.use_images=False`` and ``vlm.freeze=False``)
``gr00t`` (``Gr00tConfig``: ``use_points`` ``none`` | ``last_stage`` | ``multiscale``) and ``eo1``
(``EO1Config``: the monolithic EO1, ``use_points=True`` for EO1+Point; the LLM is fine-tuned).

Checkpoints: ``config.json`` (policy config incl. ``PTv3Config``, ``VLMConfig``,
``PointCloudConfig``) + ``model.safetensors`` (weights + normalisation buffers). A frozen VLM is
not written: loading rebuilds it from ``config.vlm`` (the local weights directory, or the
deterministic tiny build). An unfrozen VLM is saved with the rest.

Layout (one folder per policy, as in LeRobot): ``config.py`` (``PolicyConfig``, the registry, JSON),
``base.py`` (``Policy``), ``factory.py``, ``layers.py``, ``normalize.py``; ``pointact/``, ``gr00t/`` and
``eo1/`` each hold ``configuration_<name>.py`` (torch-free) and ``modeling_<name>.py`` (PointACT also
``heads.py``). Configs import eagerly (which registers them); the modeling classes load on first use.
"""

from __future__ import annotations

from pointact.policy.config import (
    POLICY_CONFIGS,
    PolicyConfig,
    policy_config_from_dict,
    register_policy_config,
)
from pointact.policy.eo1.configuration_eo1 import EO1Config
from pointact.policy.gr00t.configuration_gr00t import Gr00tConfig
from pointact.policy.pointact.configuration_pointact import ClassificationConfig, PointACTConfig
from pointact.registry import lazy_exports

__all__ = [
    "POLICY_CONFIGS",
    "ClassificationConfig",
    "EO1Config",
    "EO1Policy",
    "Gr00tConfig",
    "Gr00tPolicy",
    "PointACTConfig",
    "PointACTPolicy",
    "Policy",
    "PolicyConfig",
    "load_policy",
    "make_policy",
    "policy_config_from_dict",
    "register_policy",
    "register_policy_config",
]

_LAZY = {
    "Policy": "pointact.policy.base",
    "PointACTPolicy": "pointact.policy.pointact.modeling_pointact",
    "Gr00tPolicy": "pointact.policy.gr00t.modeling_gr00t",
    "EO1Policy": "pointact.policy.eo1.modeling_eo1",
    "make_policy": "pointact.policy.factory",
    "load_policy": "pointact.policy.factory",
    "register_policy": "pointact.policy.factory",
}

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)
