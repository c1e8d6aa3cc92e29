"""Closed-loop evaluation: one entry point, rollouts, success statistics, plots and videos.

:func:`evaluate` runs a checkpoint (or an actor) on any environment of the registry
(:func:`pointact.envs.base.register_env`: the built-in ``metaworld``, ``libero`` and ``rlbench``
register themselves as a plugin does) under its :class:`~pointact.envs.base.EvalProtocol`
(:mod:`pointact.eval.runner`). Below it: the one rollout loop (:mod:`pointact.eval.rollout`:
actors), the choice of chunk or keyframe control (:mod:`pointact.eval.control`), the benchmarks'
runners (:mod:`.metaworld`, :mod:`.libero`, :mod:`.rlbench`, which import their simulators lazily)
and the results writer (:mod:`pointact.eval.results`).
"""

from __future__ import annotations

from pointact.envs.base import EvalProtocol
from pointact.eval.runner import evaluate
from pointact.eval.stats import SuccessStats, wilson_interval

__all__ = ["EvalProtocol", "SuccessStats", "evaluate", "wilson_interval"]
