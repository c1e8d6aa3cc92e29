"""PointACT (point-action expert + heads), the ablation baselines, save/load.

Configs (torch-free) import eagerly; the modeling classes load on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

from pointact.policy.configs import (
    POLICY_CONFIGS,
    ClassificationConfig,
    Gr00tConfig,
    PointACTConfig,
    PolicyConfig,
    policy_config_from_dict,
)

__all__ = [
    "POLICY_CONFIGS",
    "ClassificationConfig",
    "Gr00tConfig",
    "Gr00tPolicy",
    "PointACTConfig",
    "PointACTPolicy",
    "Policy",
    "PolicyConfig",
    "load_policy",
    "make_policy",
    "policy_config_from_dict",
]

_LAZY = {
    "Policy": "pointact.policy.base",
    "PointACTPolicy": "pointact.policy.pointact",
    "Gr00tPolicy": "pointact.policy.gr00t",
    "make_policy": "pointact.policy.factory",
    "load_policy": "pointact.policy.factory",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'pointact.policy' has no attribute {name!r}")
