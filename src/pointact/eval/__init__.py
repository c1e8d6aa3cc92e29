"""Rollout harnesses, success statistics, plots and videos.

One rollout loop (:mod:`pointact.eval.rollout`: actors, :class:`EvalProtocol`) and one results
writer (:mod:`pointact.eval.results`) under small per-benchmark adapters.
``evaluate(checkpoint, env="metaworld", **opts)`` dispatches to the benchmark's harness:
:func:`pointact.eval.metaworld.evaluate_metaworld` (embedded, runs on a CPU),
``pointact.eval.libero.evaluate_libero`` or ``pointact.eval.rlbench.evaluate_rlbench``; an
environment registered with :func:`pointact.envs.base.register_env` runs through
:func:`evaluate_registered`. Harnesses import their simulators lazily.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pointact.eval.stats import SuccessStats, wilson_interval

__all__ = ["HARNESSES", "SuccessStats", "evaluate", "evaluate_registered", "wilson_interval"]

#: benchmark -> (module, function) of its evaluation harness
HARNESSES: dict[str, tuple[str, str]] = {
    "metaworld": ("pointact.eval.metaworld", "evaluate_metaworld"),
    "libero": ("pointact.eval.libero", "evaluate_libero"),
    "rlbench": ("pointact.eval.rlbench", "evaluate_rlbench"),
}


def evaluate(checkpoint: Any, env: str = "metaworld", **opts: Any) -> dict[str, Any]:
    """Evaluate a checkpoint directory on ``env``; returns the harness's results dict."""
    if env not in HARNESSES:
        raise ValueError(f"unknown benchmark {env!r}; choose one of {sorted(HARNESSES)} or evaluate a registered "
                         "environment with evaluate_registered")
    module_name, fn_name = HARNESSES[env]
    module = importlib.import_module(module_name)
    return getattr(module, fn_name)(checkpoint, **opts)


def evaluate_registered(checkpoint: str | Path, env: Any, tasks: Sequence[str] | None = None, protocol: Any = None,
                        *, out_dir: str | Path | None = None, device: str = "cpu",
                        progress: bool = True) -> dict[str, Any]:
    """Evaluate a checkpoint on a registered environment (an ``EnvSpec`` or its name).

    ``tasks``: default the spec's; ``protocol``: an :class:`~pointact.eval.rollout.EvalProtocol`
    (default its defaults). The checkpoint acts through its own chunk queue.
    """
    from pointact.data.inference import InferencePolicy
    from pointact.envs.base import EnvSpec, get_env_spec
    from pointact.eval.rollout import ChunkActor, EvalProtocol, evaluate_episodes

    spec = env if isinstance(env, EnvSpec) else get_env_spec(str(env))
    tasks = list(tasks or spec.tasks)
    if not tasks:
        raise ValueError(f"environment {spec.name!r} was registered without default tasks; pass tasks (--tasks)")
    protocol = protocol or EvalProtocol()
    model = InferencePolicy.from_checkpoint(checkpoint, device=device)
    n_exec = protocol.n_action_steps or model.processor.n_action_steps
    return evaluate_episodes(spec.factory, tasks, ChunkActor(model, n_exec), protocol, env={"benchmark": spec.name},
                             out_dir=out_dir, label=model.processor.policy_type, progress=progress,
                             n_action_steps=n_exec, checkpoint=str(checkpoint),
                             chart_title=f"{spec.name} success rate (95% Wilson CI)")
