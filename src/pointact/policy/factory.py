"""Policy registry: ``policy_type`` -> modeling class (imported lazily), ``make_policy``, ``load_policy``.

A new policy registers its config (``@register_policy_config``) and its modeling class
(``register_policy("name", "package.module:Class")`` or the class itself); see docs/extending.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pointact.policy.config import POLICY_CONFIGS, PolicyConfig
from pointact.registry import Registry

if TYPE_CHECKING:
    from pointact.policy.base import Policy

__all__ = ["POLICY_CLASSES", "load_policy", "make_policy", "register_policy"]

#: policy_type -> modeling class, as "module:Class" (imported on first use, so no torch before it).
POLICY_CLASSES: Registry[type[Policy]] = Registry("policy_type", lazy=True, hint=POLICY_CONFIGS.hint)


def register_policy(policy_type: str, target: str | type[Policy], *, replace: bool = False) -> None:
    """Register the modeling class (``"module:Class"`` or the class) of a ``policy_type`` whose config
    is registered (``pointact.policy.config.register_policy_config``)."""
    if policy_type not in POLICY_CONFIGS:
        raise ValueError(f"register the config of {policy_type!r} first (pointact.policy.config.register_policy_config)")
    POLICY_CLASSES.register(policy_type, target, replace=replace)


register_policy("pointact", "pointact.policy.pointact.modeling_pointact:PointACTPolicy")
register_policy("gr00t", "pointact.policy.gr00t.modeling_gr00t:Gr00tPolicy")
register_policy("eo1", "pointact.policy.eo1.modeling_eo1:EO1Policy")


def policy_class(policy_type: str) -> type[Policy]:
    """The modeling class of ``policy_type`` (``UnknownNameError``, a ``ValueError``, lists the near names)."""
    return POLICY_CLASSES.get(policy_type)


def make_policy(config: PolicyConfig) -> Policy:
    """Build the policy that ``config`` describes (random init; PTv3 weights if configured)."""
    if not isinstance(config, PolicyConfig):
        raise ValueError(f"make_policy needs a PolicyConfig (e.g. PointACTConfig.tiny()), got {type(config).__name__}")
    return policy_class(config.policy_type)(config)


def load_policy(directory: str | Path) -> Policy:
    """Load any policy saved with ``save_pretrained`` (dispatches on ``policy_type`` in config.json)."""
    from pointact.policy.base import Policy

    return Policy.from_pretrained(directory)
