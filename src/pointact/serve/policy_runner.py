"""The server's runner of a checkpoint: a thin adapter from the server's protocol to ``InferencePolicy``.

``PolicyCheckpointRunner(InferencePolicy.from_checkpoint(checkpoint_dir))`` serves exactly the
object ``pointact eval`` runs (``pointact.data.inference``), so a served checkpoint sees exactly
the batches the evaluation and the training dataset (augmentation off) build. The observation
schema sent to clients is derived from the processor (``pointact.serve.schema.spec_from_processor``):
a client renders exactly the cameras the policy was trained on. Each request is a batch of one;
the reply is the ``(H, A)`` chunk in robot units. The metadata frame also carries the processor itself.
"""

from __future__ import annotations

import time
from typing import Any

from pointact.serve.runner import PolicyRunner, RunnerInfo, check_grid_extent
from pointact.serve.schema import ObservationError, spec_from_processor


class PolicyCheckpointRunner(PolicyRunner):
    """A loaded checkpoint behind the server (``infer`` = one batch of one through ``model``).

    ``model``: a :class:`pointact.data.inference.InferencePolicy`; its policy is moved to
    ``device`` (None: left where it is) and put in eval mode.
    """

    vlm_reuse: Any = None  # a pointact.serve.vlm_reuse.VLMTokenReuse (`pointact serve --vlm-reuse-s S`), or None

    def __init__(self, model: Any, device: str | None = None) -> None:
        self.model = model
        if device is not None:
            model.policy.to(device)
        model.policy.eval()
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
        actions = self.model.predict_batch(batch)[0]  # copied to the host: the device has finished
        predict_ms = (time.perf_counter() - start) * 1e3
        return {"actions": actions, "policy_timing": {"preprocess_ms": prep_ms, "predict_ms": predict_ms}}

    def reset(self) -> None:
        self.model.reset()
        if self.vlm_reuse is not None:
            self.vlm_reuse.reset()

    def metadata(self) -> dict[str, Any]:
        """The base metadata plus ``processor``: the checkpoint's full inference-chain description."""
        return {**super().metadata(), "processor": self.processor.to_dict()}
