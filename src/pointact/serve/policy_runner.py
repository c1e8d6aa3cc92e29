"""Serve a saved policy checkpoint: raw observation -> the checkpoint's processor -> ``predict_action_chunk``.

``load_runner(checkpoint_dir)`` loads the policy and its processor (``processor.json``, written
by training; see ``pointact.policy.processor``) with ``pointact.data.load_checkpoint_policy``,
the same loader ``pointact eval`` uses, so a served checkpoint sees exactly the batches the
evaluation and the training dataset (augmentation off) build. The observation schema sent to
clients is derived from the processor (``pointact.serve.schema.spec_from_processor``): a client
renders exactly the cameras the policy was trained on. Each request is a batch of one; the reply
is the ``(H, A)`` chunk in robot units. The metadata frame also carries the processor itself.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from pointact.serve.runner import PolicyRunner, RunnerInfo, check_grid_extent
from pointact.serve.schema import ObservationError, spec_from_processor

logger = logging.getLogger(__name__)


class PolicyCheckpointRunner(PolicyRunner):
    """A checkpoint's policy + processor behind the server (``infer`` = one ``predict_action_chunk``).

    ``model``: a ``pointact.data.CheckpointPolicy`` (policy and processor, checked against each other).
    """

    vlm_reuse: Any = None  # a pointact.serve.vlm_reuse.VLMTokenReuse (`pointact serve --vlm-reuse-s S`), or None

    def __init__(self, model: Any, device: str = "cpu") -> None:
        self.model = model
        self.model.policy.to(device).eval()
        self.device = device
        p = model.processor
        self.processor = p
        self.info = RunnerInfo(policy_type=p.policy_type, action_dim=p.action_dim, chunk_size=p.chunk_size,
                               n_action_steps=p.n_action_steps)
        self.spec = spec_from_processor(p)

    def make_batch(self, obs: dict) -> dict:
        """One validated raw observation -> the collated policy batch (B = 1) of docs/architecture.md."""
        return self.model.batch([obs])

    def infer(self, obs: dict) -> dict:
        start = time.perf_counter()
        try:
            batch = self.make_batch(obs)
        except ValueError as err:  # the data chain names what is wrong with this observation
            raise ObservationError(f"the observation cannot be turned into a policy input: {err}") from err
        if "coord" in batch:
            check_grid_extent(batch["coord"], self.model.policy.config.grid_size_m)
        prep_ms = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        if self.vlm_reuse is not None:  # pointact.serve.vlm_reuse: frozen-VLM tokens kept between calls
            batch = self.vlm_reuse.fill(self.model.policy, batch)
        chunk = self.model.policy.predict_action_chunk(batch)
        if chunk.is_cuda:
            import torch

            torch.cuda.synchronize(chunk.device)
        actions = chunk[0].float().cpu().numpy()
        predict_ms = (time.perf_counter() - start) * 1e3
        return {"actions": actions, "policy_timing": {"preprocess_ms": prep_ms, "predict_ms": predict_ms}}

    def reset(self) -> None:
        self.model.policy.reset()
        if self.vlm_reuse is not None:
            self.vlm_reuse.reset()

    def metadata(self) -> dict[str, Any]:
        """The base metadata plus ``processor``: the checkpoint's full inference-chain description."""
        return {**super().metadata(), "processor": self.processor.to_dict()}


def load_runner(checkpoint: str | Path, cameras: tuple[str, ...] | None = None, device: str = "cpu") -> PolicyCheckpointRunner:
    """Load a checkpoint directory for serving (policy + processor, see the module doc).

    ``cameras``: the VLM views in training order, needed only for checkpoints written before
    processors existed whose run does not name them; for a checkpoint with ``processor.json`` they
    must equal its views. Raises ``ValueError`` for a directory that is no checkpoint, a processor
    that disagrees with the policy configuration, or cameras that cannot be determined.
    """
    from pointact.data.processor import load_checkpoint_policy

    model = load_checkpoint_policy(checkpoint, device=device, cameras=cameras)
    runner = PolicyCheckpointRunner(model, device=device)
    p = model.processor
    logger.info(
        "loaded %s from %s: H=%d (execute %d) A=%d S=%d VLM views %s at %s px, cloud from %s",
        p.policy_type, checkpoint, p.chunk_size, p.n_action_steps, p.action_dim, p.state_dim,
        list(p.image_cameras), p.image_size, list(p.depth_cameras) if p.use_points else "none",
    )
    return runner
