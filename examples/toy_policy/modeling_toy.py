"""The toy policy's model: ``compute_loss`` and ``predict_normalized`` are all a policy must write.

:class:`pointact.policy.Policy` does the rest: batch checks, the VLM context (``ctx.vlm``
``(B, L, vlm_proj_dim)`` with ``ctx.vlm_mask`` ``(B, L)``), the normalised state ``ctx.state``
``(B, S)``, action normalisation, save / load (closed-loop control on raw observations:
``pointact.data.InferencePolicy``).
"""

from __future__ import annotations

import torch
from torch import nn

from pointact.policy import Policy

from .configuration_toy import ToyMLPConfig


class ToyMLPPolicy(Policy):
    config_class = ToyMLPConfig

    def __init__(self, config: ToyMLPConfig):
        super().__init__(config)
        h, a = config.chunk_size, config.action_dim
        self.mlp = nn.Sequential(nn.Linear(config.state_dim + config.vlm_proj_dim, config.hidden), nn.GELU(),
                                 nn.Linear(config.hidden, h * a))

    def predict_normalized(self, ctx) -> torch.Tensor:
        """The chunk ``(B, H, A)`` in normalised action units."""
        mask = ctx.vlm_mask.unsqueeze(-1).to(ctx.vlm.dtype)
        pooled = (ctx.vlm * mask).sum(1) / mask.sum(1).clamp_min(1.0)  # (B, vlm_proj_dim)
        out = self.mlp(torch.cat([ctx.state, pooled], dim=-1))
        return out.view(-1, self.config.chunk_size, self.config.action_dim)

    def compute_loss(self, ctx, action: torch.Tensor, valid: torch.Tensor):
        """Mean squared error over the valid (not padded) steps of the normalised chunk."""
        err = (self.predict_normalized(ctx) - action).square().mean(-1)  # (B, H)
        loss = (err * valid).sum() / valid.sum().clamp_min(1)
        return loss, {"mse": loss.detach()}
