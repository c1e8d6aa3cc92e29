"""Metric sinks for the training loop: TensorBoard (default), Weights & Biases, or none."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Protocol

from pointact.registry import require_extra

log = logging.getLogger(__name__)


class MetricLogger(Protocol):
    def log(self, metrics: dict[str, float], step: int) -> None: ...

    def close(self) -> None: ...


class NullLogger:
    def log(self, metrics: dict[str, float], step: int) -> None:
        return None

    def close(self) -> None:
        return None


class JsonlLogger:
    """Appends one JSON line per logging step to ``<run_dir>/metrics.jsonl`` (always on, easy to parse)."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "a")  # noqa: SIM115 - kept open for the whole run

    def log(self, metrics: dict[str, float], step: int) -> None:
        self._f.write(json.dumps({"step": step, **metrics}) + "\n")
        self._f.flush()

    def close(self) -> None:
        self._f.close()


class TensorBoardLogger:
    def __init__(self, log_dir: Path):
        tensorboard = require_extra("torch.utils.tensorboard", "train", "logger='tensorboard' (tensorboard)",
                                    note="or pass --logger=none")
        self._writer = tensorboard.SummaryWriter(log_dir=str(log_dir))

    def log(self, metrics: dict[str, float], step: int) -> None:
        for key, value in metrics.items():
            self._writer.add_scalar(key, value, step)
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class WandbLogger:
    def __init__(self, project: str, name: str, config: dict[str, Any], run_dir: Path):
        wandb = require_extra("wandb", "wandb", "logger='wandb' (Weights & Biases)", note="or use --logger=tensorboard")
        self._wandb = wandb
        self._run = wandb.init(project=project, name=name, config=config, dir=str(run_dir), resume="allow")

    def log(self, metrics: dict[str, float], step: int) -> None:
        self._run.log(metrics, step=step)

    def close(self) -> None:
        self._run.finish()


class MultiLogger:
    def __init__(self, loggers: list[MetricLogger]):
        self.loggers = loggers

    def log(self, metrics: dict[str, float], step: int) -> None:
        for logger in self.loggers:
            logger.log(metrics, step)

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()


def make_logger(kind: str, run_dir: Path, *, name: str, config: dict[str, Any], project: str) -> MetricLogger:
    """The configured sink plus ``metrics.jsonl`` in ``run_dir``."""
    loggers: list[MetricLogger] = []
    if kind == "tensorboard":
        loggers.append(TensorBoardLogger(run_dir / "tensorboard"))
    elif kind == "wandb":
        loggers.append(WandbLogger(project, name, config, run_dir))
    elif kind != "none":
        raise ValueError(f"logger must be 'tensorboard', 'wandb' or 'none', got {kind!r}")
    loggers.append(JsonlLogger(run_dir / "metrics.jsonl"))
    return MultiLogger(loggers)
