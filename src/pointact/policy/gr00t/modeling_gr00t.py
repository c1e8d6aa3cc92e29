"""GR00T(arch) baselines: a DiT action expert trained with flow matching (paper §III-B, §IV ablations).

Sequence ``[state token; H noisy action tokens]`` (``(B, 1+H, D)``) with learned positions; each
DiT block: adaLN-modulated self-attention (timestep conditioning), cross-attention on the context,
adaLN-modulated FFN. The context is the projected VLM tokens ``(B, L, vlm_proj_dim)``, plus:

- ``use_points="last_stage"`` (GR00T(arch)+Point): every point of the last PTv3 encoder stage,
  MLP-projected, padded per sample with a key mask;
- ``use_points="multiscale"``: ``multiscale_k`` points sampled evenly along the serialized order
  of every encoder stage, one MLP per stage, concatenated.

Flow matching (τ = 1 is data): ``x_τ = τ·a + (1-τ)·ε``, target velocity ``a - ε``, loss MSE over
valid steps; inference integrates ``dx/dτ = v`` with ``num_inference_steps`` Euler steps from noise.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from pointact.policy.base import Policy, PolicyContext, load_ptv3_into
from pointact.policy.flow_matching import euler_integrate, flow_interpolate, inference_noise, sample_flow_time
from pointact.policy.gr00t.configuration_gr00t import Gr00tConfig
from pointact.policy.layers import (
    CrossAttention,
    FeedForward,
    SelfAttention,
    masked_mean,
    packed_to_padded,
    timestep_embedding,
)
from pointact.ptv3.structure import grid_sample

__all__ = ["DiTBlock", "Gr00tPolicy"]


class DiTBlock(nn.Module):
    """adaLN-zero self-attention, cross-attention to the context, adaLN-zero FFN."""

    def __init__(self, dim: int, ctx_dim: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.attn = SelfAttention(dim, heads, dropout)
        self.norm_ca = nn.LayerNorm(dim)
        self.cross = CrossAttention(dim, ctx_dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.mlp = FeedForward(dim, mlp_ratio, dropout)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(
        self,
        x: torch.Tensor,
        temb: torch.Tensor,
        ctx: torch.Tensor,
        ctx_mask: torch.Tensor,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """``x (B, T, D)``, ``temb (B, D)``, ``ctx (B, L, Dc)``, ``ctx_mask (B, L)``; ``kv`` =
        ``self.cross.project_kv(ctx)`` if already computed (the context is fixed over flow steps)."""
        s1, c1, g1, s2, c2, g2 = self.ada(temb).unsqueeze(1).chunk(6, dim=-1)  # (B, 1, D) each
        x = x + g1 * self.attn(self.norm1(x) * (1 + c1) + s1)
        x = x + self.cross(self.norm_ca(x), ctx, ctx_mask, kv=kv)
        return x + g2 * self.mlp(self.norm2(x) * (1 + c2) + s2)


class Gr00tPolicy(Policy):
    """GR00T(arch) / GR00T(arch)+Point / multi-scale concatenation, by ``config.use_points``."""

    config_class = Gr00tConfig

    def __init__(self, config: Gr00tConfig):
        super().__init__(config)
        cfg = self.config
        d, a, ctx_dim = cfg.d_model, cfg.action_dim, cfg.vlm_proj_dim
        self.state_encoder = nn.Sequential(nn.Linear(cfg.state_dim, d), nn.GELU(), nn.Linear(d, d))
        self.action_in = nn.Linear(a, d)
        self.action_time = nn.Sequential(nn.Linear(2 * d, d), nn.SiLU(), nn.Linear(d, d))
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.pos_emb = nn.Parameter(torch.randn(1 + cfg.chunk_size, d) * 0.02)
        self.blocks = nn.ModuleList(
            DiTBlock(d, ctx_dim, cfg.n_heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.n_layers)
        )
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.action_out = nn.Linear(d, a)
        self.grad_ckpt = False
        self.point_encoder = None
        if cfg.use_points != "none":
            from pointact.ptv3 import PointTransformerV3

            self.point_encoder = PointTransformerV3(cfg.ptv3)
            if cfg.pretrained_ptv3_path:
                load_ptv3_into(self.point_encoder, cfg.pretrained_ptv3_path)
            widths = list(cfg.ptv3.enc_channels)
            used = widths[-1:] if cfg.use_points == "last_stage" else widths
            self.point_proj = nn.ModuleList(
                nn.Sequential(nn.LayerNorm(w), nn.Linear(w, ctx_dim), nn.GELU(), nn.Linear(ctx_dim, ctx_dim))
                for w in used
            )

    def gradient_checkpointing_enable(self) -> None:
        """Recompute each DiT block in backward."""
        self.grad_ckpt = True

    # ------------------------------------------------------------------------------ context
    def _point_context(self, ctx: PolicyContext) -> tuple[torch.Tensor, torch.Tensor]:
        """Point tokens ``(B, Lp, vlm_proj_dim)`` and mask ``(B, Lp)``."""
        cfg = self.config
        keep, offset = grid_sample(ctx.coord, ctx.offset, cfg.grid_size_m)  # one point per voxel
        stages = self.point_encoder.forward_stages(ctx.coord[keep], ctx.feat[keep], offset, cfg.grid_size_m)
        if cfg.use_points == "last_stage":
            st = stages[-1]
            idx, valid = packed_to_padded(st.offset)
            return self.point_proj[0](st.feat[idx]), valid
        k = cfg.multiscale_k
        toks, masks = [], []
        ar = torch.arange(k, device=ctx.coord.device)
        for proj, st in zip(self.point_proj, stages):
            start = torch.cat([st.offset.new_zeros(1), st.offset[:-1]])
            n = (st.offset - start).unsqueeze(1)  # (B, 1)
            pos = torch.where(n >= k, (ar * n) // k, ar.clamp_max(n - 1))  # evenly along the stored order
            toks.append(proj(st.feat[start.unsqueeze(1) + pos]))
            masks.append(ar.unsqueeze(0) < n)
        return torch.cat(toks, 1), torch.cat(masks, 1)

    def _context(self, ctx: PolicyContext) -> tuple[torch.Tensor, torch.Tensor]:
        if self.point_encoder is None:
            return ctx.vlm, ctx.vlm_mask
        pts, pmask = self._point_context(ctx)
        return torch.cat([ctx.vlm, pts.to(ctx.vlm.dtype)], 1), torch.cat([ctx.vlm_mask, pmask], 1)

    # ------------------------------------------------------------------------------ DiT
    def velocity(
        self,
        x: torch.Tensor,
        tau: torch.Tensor,
        state: torch.Tensor,
        context: torch.Tensor,
        mask: torch.Tensor,
        kvs: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> torch.Tensor:
        """Velocity ``(B, H, A)`` of noisy actions ``x (B, H, A)`` at flow times ``tau (B,)``.

        ``kvs``: each block's ``cross.project_kv(context)``, computed once per prediction.
        """
        d = self.config.d_model
        temb_raw = timestep_embedding(tau * 1000.0, d)  # (B, D)
        a = self.action_in(x)  # (B, H, D)
        a = self.action_time(torch.cat([a, temb_raw.unsqueeze(1).expand_as(a)], -1))
        tokens = torch.cat([self.state_encoder(state).unsqueeze(1), a], 1) + self.pos_emb  # (B, 1+H, D)
        temb = self.time_mlp(temb_raw)
        for i, blk in enumerate(self.blocks):
            if self.grad_ckpt and self.training:
                tokens = checkpoint(blk, tokens, temb, context, mask, use_reentrant=False)
            else:
                tokens = blk(tokens, temb, context, mask, kv=None if kvs is None else kvs[i])
        shift, scale = self.final_ada(temb).unsqueeze(1).chunk(2, -1)
        return self.action_out(self.final_norm(tokens[:, 1:]) * (1 + scale) + shift)

    def compute_loss(
        self, ctx: PolicyContext, action: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        context, mask = self._context(ctx)
        tau = sample_flow_time(action.shape[0], self.config.timestep_beta, action.device)  # (B,)
        x, target = flow_interpolate(action, torch.randn_like(action), tau)
        v = self.velocity(x, tau, ctx.state, context, mask)
        loss = masked_mean(F.mse_loss(v, target, reduction="none"), valid)
        return loss, {"flow_mse": loss}

    def predict_normalized(self, ctx: PolicyContext, noise: torch.Tensor | None = None) -> torch.Tensor:
        cfg = self.config
        context, mask = self._context(ctx)
        b = ctx.state.shape[0]
        if noise is None:
            noise = inference_noise(b, cfg.chunk_size, cfg.action_dim, cfg.noise_seed, ctx.state.device)
        kvs = [blk.cross.project_kv(context) for blk in self.blocks]  # the context is fixed over the steps
        return euler_integrate(
            lambda x, tau: self.velocity(x, tau, ctx.state, context, mask, kvs), noise, cfg.num_inference_steps
        )

    def sample_actions(self, batch: dict[str, Any], noise: torch.Tensor) -> torch.Tensor:
        """Like ``predict_action_chunk`` with explicit initial noise ``(B, H, A)``."""
        with torch.no_grad():
            ctx = self.build_context(batch)
            return self.action_normalizer.unnormalize(self.predict_normalized(ctx, noise))
