"""Training loop, optimiser and schedule, atomic checkpoints with exact resume, experiment registry.

Public API: ``TrainConfig``, ``OptimConfig``, ``ScheduleConfig`` (torch-free configs);
``get_config(name, overrides)``, ``list_experiments()``, ``EXPERIMENTS`` (the registry);
``apply_overrides``; ``train(cfg, ...) -> TrainResult`` (``Trainer(cfg, ...).run()``, the loop in parts);
``TrainablePolicy`` (what the trainer needs from a policy); ``CheckpointError``.
Names load lazily: ``from pointact.train import TrainConfig`` imports no torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "TrainConfig": "config",
    "OptimConfig": "config",
    "ScheduleConfig": "config",
    "get_config": "experiments",
    "list_experiments": "experiments",
    "EXPERIMENTS": "experiments",
    "apply_overrides": "overrides",
    "train": "trainer",
    "Trainer": "trainer",
    "TrainablePolicy": "protocol",
    "TrainResult": "trainer",
    "EvalFn": "trainer",
    "CheckpointError": "checkpoint",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    mod = _WHERE.get(name)
    if mod is None:
        raise AttributeError(f"module 'pointact.train' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"pointact.train.{mod}"), name)
    globals()[name] = value
    return value
