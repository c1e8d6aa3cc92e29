"""What the trainer needs from a policy: :class:`TrainablePolicy`.

Every :class:`pointact.policy.Policy` satisfies it; a policy written outside the package
(``train(cfg, policy=...)``) must be an ``nn.Module`` with these members. The trainer calls
nothing else on it (no ``getattr`` probing), and never reaches into its context encoding: the
frozen-VLM feature cache is handed to the policy (:meth:`TrainablePolicy.attach_vlm_feature_cache`),
which reads its training batches' VLM features through it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
from torch import nn

__all__ = ["TrainablePolicy", "check_trainable_policy"]


@runtime_checkable
class TrainablePolicy(Protocol):
    """The policy side of :func:`pointact.train.train` (an ``nn.Module`` besides)."""

    @property
    def uses_feat_stats(self) -> bool:
        """Whether :meth:`set_norm_stats` expects ``feat`` statistics besides ``state`` / ``action``."""
        ...

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Training loss on a collated batch: the differentiable scalar and ``metrics``.

        ``metrics`` maps names to detached 0-dim tensors on the policy's device (``"loss"`` among
        them). They stay tensors: the trainer reads them on the host at logging steps only, so a
        step does not wait for the device.
        """
        ...

    def set_norm_stats(self, stats: dict[str, Any]) -> None:
        """Take the training data's normalisation statistics (``state``, ``action``, maybe ``feat``)."""
        ...

    def gradient_checkpointing_enable(self) -> None:
        """Recompute activations in backward; raise ``ValueError`` saying so if unsupported."""
        ...

    def attach_vlm_feature_cache(self, root: str | Path) -> None:
        """Read the frozen VLM's features of training batches through a feature cache under ``root``;
        raise ``ValueError`` (naming ``vlm_cache_dir``) if the policy has no frozen VLM."""
        ...

    def save_pretrained(self, directory: str | Path) -> Any:
        """Write the policy's config and weights into ``directory`` (a checkpoint's model part)."""
        ...

    def load_checkpoint_weights(self, directory: str | Path) -> None:
        """Load the weights :meth:`save_pretrained` wrote (same config); ``ValueError`` if they do not fit."""
        ...


def check_trainable_policy(policy: Any) -> None:
    """Raise ``TypeError`` naming what ``policy`` lacks to be trained by :func:`pointact.train.train`."""
    members = sorted(n for n in vars(TrainablePolicy) if not n.startswith("_"))
    missing = [n for n in members if not hasattr(policy, n)]
    if not isinstance(policy, nn.Module) or missing:
        what = (["it is not a torch.nn.Module"] if not isinstance(policy, nn.Module) else []) + [
            f"it has no {', '.join(missing)}"
        ] * bool(missing)
        raise TypeError(
            f"{type(policy).__name__} cannot be trained: {'; '.join(what)}. Subclass pointact.policy.Policy, or "
            "implement pointact.train.protocol.TrainablePolicy"
        )
