"""Policy registry: ``policy_type`` -> modeling class (imported lazily), ``make_policy``, ``load_policy``."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING

from pointact.policy.config import POLICY_CONFIGS, PolicyConfig

if TYPE_CHECKING:
    from pointact.policy.base import Policy

__all__ = ["POLICY_CLASSES", "load_policy", "make_policy", "register_policy"]

#: policy_type -> "module:Class" of the modeling code.
POLICY_CLASSES: dict[str, str] = {
    "pointact": "pointact.policy.pointact.modeling_pointact:PointACTPolicy",
    "gr00t": "pointact.policy.gr00t.modeling_gr00t:Gr00tPolicy",
    "eo1": "pointact.policy.eo1.modeling_eo1:EO1Policy",
}


def register_policy(policy_type: str, target: str) -> None:
    """Register ``"module:Class"`` for a ``policy_type`` whose config is in ``POLICY_CONFIGS``."""
    if policy_type not in POLICY_CONFIGS:
        raise ValueError(f"register the config of {policy_type!r} first (config.register_policy_config)")
    POLICY_CLASSES[policy_type] = target


def policy_class(policy_type: str) -> type[Policy]:
    if policy_type not in POLICY_CLASSES:
        raise ValueError(f"unknown policy_type {policy_type!r}; registered: {sorted(POLICY_CLASSES)}")
    module, name = POLICY_CLASSES[policy_type].split(":")
    return getattr(importlib.import_module(module), name)


def make_policy(config: PolicyConfig) -> Policy:
    """Build the policy that ``config`` describes (random init; PTv3 weights if configured)."""
    if not isinstance(config, PolicyConfig):
        raise ValueError(f"make_policy needs a PolicyConfig (e.g. PointACTConfig.tiny()), got {type(config).__name__}")
    return policy_class(config.policy_type)(config)


def load_policy(directory: str | Path) -> Policy:
    """Load any policy saved with ``save_pretrained`` (dispatches on ``policy_type`` in config.json)."""
    from pointact.policy.base import Policy

    return Policy.from_pretrained(directory)
