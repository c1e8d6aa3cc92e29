"""AdamW with decoupled weight decay on matrices only, and the warm-up + cosine learning rate."""

from __future__ import annotations

import math

import torch
from torch import nn

from pointact.train.config import OptimConfig, ScheduleConfig


def lr_at(step: int, optim: OptimConfig, schedule: ScheduleConfig, total_steps: int) -> float:
    """Learning rate of optimiser step ``step`` (0-based).

    Linear warm-up ``lr·(step+1)/warmup_steps`` for ``step < warmup_steps``, then cosine from
    ``lr`` towards ``min_lr_ratio·lr``, reached at ``step = total_steps`` (or constant ``lr``).
    """
    peak = optim.lr
    warmup = schedule.warmup_steps
    if step < warmup:
        return peak * (step + 1) / warmup
    if schedule.decay == "constant":
        return peak
    span = max(total_steps - warmup, 1)
    progress = min(max((step - warmup) / span, 0.0), 1.0)
    floor = schedule.min_lr_ratio * peak
    return floor + 0.5 * (peak - floor) * (1.0 + math.cos(math.pi * progress))


#: Devices torch's fused AdamW runs on.
_FUSED_DEVICES = ("cpu", "cuda")


def _use_fused(params: list[torch.Tensor], fused: bool | None) -> bool:
    """``fused`` when given; else whether every parameter is a floating tensor on a fused device."""
    if fused is not None:
        return fused
    return all(p.is_floating_point() and p.device.type in _FUSED_DEVICES for p in params)


def build_optimizer(model: nn.Module, optim: OptimConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters; tensors with < 2 dims (biases, norms) get no weight decay.

    Fused (one kernel for all parameters) unless ``optim.fused`` is False or a parameter sits where
    torch does not fuse (see :class:`~pointact.train.config.OptimConfig`).
    """
    decay, no_decay = [], []
    for _, p in sorted(model.named_parameters(), key=lambda kv: kv[0]):
        if not p.requires_grad:
            continue
        (decay if p.ndim >= 2 else no_decay).append(p)
    if not decay and not no_decay:
        raise ValueError("the policy has no trainable parameters; check which modules the policy config freezes")
    groups = [
        {"params": decay, "weight_decay": optim.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    fused = _use_fused(decay + no_decay, optim.fused)
    return torch.optim.AdamW(groups, lr=optim.lr, betas=optim.betas, eps=optim.eps, fused=fused or None)
