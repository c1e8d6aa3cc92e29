"""Rollout harnesses, success statistics, plots and videos.

``evaluate(checkpoint, env="metaworld", **opts)`` dispatches to the benchmark's harness:
:func:`pointact.eval.metaworld.evaluate_metaworld` (embedded, runs on a CPU),
``pointact.eval.libero.evaluate_libero`` or ``pointact.eval.rlbench.evaluate_rlbench``.
Harnesses import their simulators lazily.
"""

from __future__ import annotations

import importlib
from typing import Any

from pointact.eval.stats import SuccessStats, wilson_interval

__all__ = ["HARNESSES", "SuccessStats", "evaluate", "wilson_interval"]

#: benchmark -> (module, function) of its evaluation harness
HARNESSES: dict[str, tuple[str, str]] = {
    "metaworld": ("pointact.eval.metaworld", "evaluate_metaworld"),
    "libero": ("pointact.eval.libero", "evaluate_libero"),
    "rlbench": ("pointact.eval.rlbench", "evaluate_rlbench"),
}


def evaluate(checkpoint: Any, env: str = "metaworld", **opts: Any) -> dict[str, Any]:
    """Evaluate a checkpoint directory on ``env``; returns the harness's results dict."""
    if env not in HARNESSES:
        raise ValueError(f"unknown benchmark {env!r}; choose one of {sorted(HARNESSES)}")
    module_name, fn_name = HARNESSES[env]
    module = importlib.import_module(module_name)
    return getattr(module, fn_name)(checkpoint, **opts)
