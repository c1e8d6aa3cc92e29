"""The one inference object: a checkpoint's policy with its processor, acting on raw observations.

:class:`InferencePolicy` is what every consumer of a checkpoint runs: ``pointact eval`` (every
benchmark and registered environment), ``pointact serve`` (``pointact.serve.policy_runner`` adapts
it to the server's protocol), the examples, and the trainer, which writes each checkpoint through
it. :meth:`InferencePolicy.from_checkpoint` is the one loader of a checkpoint for inference.

It lives in ``data/``, not ``policy/``: turning a raw observation into a batch is the processor's
per-sample chain (:mod:`pointact.data.processor.transforms`) plus ``collate_samples``, the very
code the training dataset runs, and imports point from ``policy`` to ``data`` (see
``docs/architecture.md``, the processor section).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pointact.data.processor.io import load_processor
from pointact.data.processor.transforms import Preprocessor
from pointact.policy.action_queue import ChunkQueuePolicy
from pointact.policy.processor import ProcessorConfig

logger = logging.getLogger(__name__)

__all__ = ["InferencePolicy"]


class InferencePolicy(ChunkQueuePolicy):
    """A policy and its processor (checked against each other): raw observations -> robot actions.

    - :meth:`batch`: raw observations (``docs/architecture.md``) -> the collated policy batch,
      exactly what the training dataset yields with augmentation off;
    - :meth:`predict` / :meth:`predict_batch`: float32 ``(B, H, A)`` chunks in robot units
      (``no_grad``, the policy in eval mode for the call);
    - :meth:`reset` / :meth:`select_action` (:class:`~pointact.policy.action_queue.ChunkQueuePolicy`):
      closed-loop control of ``num_envs`` environments, a new chunk per env when its queue of
      ``n_action_steps`` actions runs out;
    - :meth:`save_pretrained`: the checkpoint directory (``config.json``, ``model.safetensors``,
      ``processor.json``) that :meth:`from_checkpoint` loads.
    """

    def __init__(self, policy: Any, processor: ProcessorConfig) -> None:
        processor.check_policy(policy.config)
        super().__init__(processor.n_action_steps, processor.action_dim)
        self.policy = policy
        self.processor = processor
        self.preprocessor = Preprocessor(processor)

    @classmethod
    def from_checkpoint(cls, checkpoint: str | os.PathLike, device: str = "cpu") -> InferencePolicy:
        """Load a checkpoint directory (``save_pretrained`` output with ``processor.json``) onto ``device``.

        Raises ``ValueError`` for a directory that is no checkpoint, one without ``processor.json``
        (the message says how to write it) or a processor that disagrees with ``config.json``.
        """
        from pointact.policy import load_policy

        path = Path(checkpoint)
        if not (path / "config.json").is_file():
            raise ValueError(f"{path} is not a checkpoint directory (no config.json); pass a save_pretrained directory")
        policy = load_policy(path).to(device)
        model = cls(policy, load_processor(path, policy.config))
        p = model.processor
        logger.info(
            "loaded %s from %s: H=%d (execute %d) A=%d S=%d VLM views %s at %s px, cloud from %s",
            p.policy_type, path, p.chunk_size, p.n_action_steps, p.action_dim, p.state_dim,
            list(p.image_cameras), p.image_size, list(p.depth_cameras) if p.use_points else "none",
        )
        return model

    def batch(self, observations: Sequence[dict]) -> dict[str, Any]:
        """Raw observations -> the collated policy batch (``ValueError`` names a missing camera)."""
        return self.preprocessor.batch(observations)

    def predict_batch(self, batch: dict[str, Any]) -> np.ndarray:
        """A collated batch -> float32 ``(B, H, A)`` robot units: ``predict_action_chunk`` in eval mode."""
        import torch

        with torch.no_grad(), self._eval_mode():
            chunk = self.policy.predict_action_chunk(batch)
        return chunk.float().cpu().numpy()

    def predict(self, observations: Sequence[dict]) -> np.ndarray:
        """Raw observations -> one float32 ``(H, A)`` chunk each, ``(B, H, A)`` robot units."""
        return self.predict_batch(self.batch(observations))

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write the policy (``config.json``, ``model.safetensors``) and ``processor.json`` into ``directory``."""
        out = self.policy.save_pretrained(directory)
        self.processor.save(directory)
        return out

    @contextlib.contextmanager
    def _eval_mode(self) -> Iterator[None]:
        """The policy in eval mode for the call; a policy that was training (the trainer's) is restored."""
        training = bool(self.policy.training)
        if training:
            self.policy.eval()
        try:
            yield
        finally:
            if training:
                self.policy.train()
