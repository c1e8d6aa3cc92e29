"""Deterministic policy runs whose float32 outputs are pinned by ``fixtures/reference_outputs.safetensors``.

Weights are set from a per-parameter seeded generator in sorted-name order (independent of the
order modules are built in), so the reference survives refactorings that keep parameter names.
Each case records eval predictions, the expert's final tokens, the training loss, a random
projection of every parameter's gradient (one scalar per parameter, sensitive to all of it) and
which parameters get no gradient at all.
"""

from __future__ import annotations

import zlib

import torch

from pointact.policy import Gr00tConfig, PointACTConfig, make_policy
from pointact.policy._tiny import tiny_ptv3_config

from ._synth import TOKEN_DIM, make_batch

COUNTS = (60, 23, 150, 41)


def _pointact(**kw):
    return PointACTConfig.tiny(vlm=None, vlm_token_dim=TOKEN_DIM, state_dim=3, action_dim=2, **kw)


CASES = {
    # windows of 16 points: several windows per sample, padded windows for the 23-point cloud
    "pointact_regression": lambda: _pointact(),
    "pointact_no_point_cross": lambda: _pointact(cross_attn_points=False),
    "pointact_big_windows": lambda: _pointact(ptv3=tiny_ptv3_config(patch_size=64)),
    "pointact_classification": lambda: PointACTConfig.tiny(head="classification", vlm=None, vlm_token_dim=TOKEN_DIM,
                                                           state_dim=3),
    "pointact_one_sample": lambda: _pointact(),  # a batch of one (no padding anywhere)
    "pointact_no_cross": lambda: _pointact(cross_attn=False, cross_attn_points=False),
    "gr00t_point": lambda: Gr00tConfig.tiny(use_points="last_stage", vlm=None, vlm_token_dim=TOKEN_DIM, state_dim=3,
                                            action_dim=2, noise_seed=0),
}


def set_weights(policy: torch.nn.Module) -> None:
    """Deterministic weights: ``N(0, 1/fan_in)`` matrices, ``1 + 0.1·N`` norm weights, ``0.1·N`` the rest."""
    with torch.no_grad():
        for name, p in sorted(policy.named_parameters()):
            g = torch.Generator().manual_seed(zlib.crc32(name.encode()))
            r = torch.randn(p.shape, generator=g, dtype=torch.float64)
            if p.dim() >= 2:
                value = r / (p[0].numel() ** 0.5)
            elif "norm" in name and name.endswith("weight"):
                value = 1 + 0.1 * r
            else:
                value = 0.1 * r
            p.copy_(value.to(p.dtype))


def build(name: str):
    cfg = CASES[name]()
    policy = make_policy(cfg)
    set_weights(policy)
    keypoint = getattr(cfg, "head", "") == "classification"
    counts = [150] if name == "pointact_one_sample" else list(COUNTS)
    batch = make_batch(counts, state_dim=cfg.state_dim, action_dim=cfg.action_dim, chunk=cfg.chunk_size,
                       seed=3, keypoint=keypoint)
    return policy, batch


def run_case(name: str) -> dict[str, torch.Tensor]:
    """float32 outputs of case ``name`` (eval predictions, expert tokens, train loss, gradient projections)."""
    policy, batch = build(name)
    out: dict[str, torch.Tensor] = {}
    policy.eval()
    out["predict"] = policy.predict_action_chunk(batch)
    if hasattr(policy, "expert"):
        with torch.no_grad():
            point, z_a = policy._expert(policy.build_context(batch))
        out["z_a"] = z_a
        out["point_feat"] = point.feat
    policy.train()
    torch.manual_seed(11)  # order shuffling / flow-matching noise
    loss, _ = policy(batch)
    loss.backward()
    out["loss"] = loss.detach().reshape(1)
    proj = []
    for pname, p in sorted(policy.named_parameters()):
        g = torch.Generator().manual_seed(zlib.crc32(pname.encode()) + 1)
        r = torch.randn(p.shape, generator=g)
        proj.append((p.grad * r).sum() if p.grad is not None else torch.tensor(0.0))
    out["grad_proj"] = torch.stack(proj)
    # which parameters the loss cannot reach (grad None, skipped by optimisers: weight decay included)
    out["grad_is_none"] = torch.tensor([p.grad is None for _, p in sorted(policy.named_parameters())], dtype=torch.uint8)
    return out
