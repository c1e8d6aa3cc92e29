"""Training loop, optimiser and schedule, atomic checkpoints with exact resume, experiment registry.

Public API: ``TrainConfig``, ``OptimConfig``, ``ScheduleConfig`` (torch-free configs);
``get_config(name, overrides)``, ``list_experiments()``, ``EXPERIMENTS`` (the registry);
``apply_overrides``; ``train(cfg, ...) -> TrainResult`` (``Trainer(cfg, ...).run()``, the loop in parts);
``TrainablePolicy`` (what the trainer needs from a policy); ``CheckpointError``.
Names load lazily: ``from pointact.train import TrainConfig`` imports no torch.
"""

from __future__ import annotations

from pointact.registry import lazy_exports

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

__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
