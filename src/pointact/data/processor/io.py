"""A checkpoint's processor on disk: write ``processor.json`` at training, read and check it at load.

:func:`write_processor` writes it beside ``config.json``, checked against it;
:func:`load_processor` reads it and checks it against the policy configuration (a disagreement
names both values). A checkpoint directory without ``processor.json`` is refused with the fix
(build it from the run's configurations and store, write it once).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from pointact.policy.processor import PROCESSOR_NAME, ProcessorConfig

__all__ = ["load_processor", "write_processor"]


def write_processor(checkpoint: str | os.PathLike, processor: ProcessorConfig) -> Path:
    """Write ``processor.json`` into a checkpoint directory, checked against its ``config.json``."""
    from pointact.policy.config import policy_config_from_dict

    path = Path(checkpoint)
    if not (path / "config.json").is_file():
        raise ValueError(f"{path} is not a checkpoint directory (no config.json)")
    processor.check_policy(policy_config_from_dict(json.loads((path / "config.json").read_text())), str(path))
    return processor.save(path)


def load_processor(checkpoint: str | os.PathLike, policy_config: Any) -> ProcessorConfig:
    """The checkpoint's ``processor.json``, checked against ``policy_config`` (its ``config.json``).

    Raises :class:`~pointact.policy.processor.ProcessorMismatchError` naming both values where they
    disagree, and ``ValueError`` saying how to write one when the directory has none.
    """
    path = Path(checkpoint)
    if not (path / PROCESSOR_NAME).is_file():
        raise ValueError(
            f"{path / PROCESSOR_NAME} is missing, so the observation chain this checkpoint was trained with is "
            "unknown; write it once from the run's configurations and episode store: "
            f"pointact.data.processor.write_processor({str(path)!r}, build_processor(policy_config, data_config, "
            "store_path)), with the 'policy' and 'data' sections of the run's train_config.json"
        )
    processor = ProcessorConfig.read(path)
    processor.check_policy(policy_config, str(path))
    return processor
