"""Helpers for the ptv3 tests: small synthetic tabletop clouds, packing, a tiny config."""

from __future__ import annotations

import torch

from pointact.ptv3 import PTv3Config, grid_sample


def tabletop_cloud(n: int, seed: int, grid_size: float = 0.02, channels: int = 6):
    """A table plane with a box on it, one point per ``grid_size`` voxel, at most ``n`` points.

    Returns coord (n', 3) float32 metres and feat (n', channels) float32 = [xyz, rgb, ...].
    """
    g = torch.Generator().manual_seed(seed)
    m = 4 * n
    table = torch.rand(m, 3, generator=g) * torch.tensor([0.6, 0.4, 0.0])
    centre = torch.rand(3, generator=g) * torch.tensor([0.4, 0.2, 0.0]) + 0.1
    box = centre + (torch.rand(m, 3, generator=g) - torch.tensor([0.5, 0.5, 0.0])) * torch.tensor([0.1, 0.1, 0.15])
    coord = torch.cat([table, box]) + torch.tensor([0.3, -0.2, 0.7])
    keep, _ = grid_sample(coord, torch.tensor([coord.shape[0]]), grid_size)
    coord = coord[keep][torch.randperm(keep.shape[0], generator=g)[:n]]
    feat = torch.cat([coord, torch.rand(coord.shape[0], channels - 3, generator=g)], 1)
    return coord.float(), feat.float()


def pack(clouds):
    """List of (coord, feat) -> packed coord, feat, offset."""
    coord = torch.cat([c for c, _ in clouds])
    feat = torch.cat([f for _, f in clouds])
    offset = torch.cumsum(torch.tensor([c.shape[0] for c, _ in clouds]), 0)
    return coord, feat, offset


def tiny_config(**overrides) -> PTv3Config:
    """Three stages, four blocks at stage 1 (all four curves shape the features), small windows."""
    base = dict(
        in_channels=6, stride=(2, 2), enc_depths=(1, 4, 2), enc_channels=(16, 32, 64),
        enc_num_head=(2, 4, 4), enc_patch_size=(48, 24, 16), dec_depths=(1, 1), dec_channels=(16, 32),
        dec_num_head=(2, 4), dec_patch_size=(48, 24), enc_mode=False,
    )
    return PTv3Config(**{**base, **overrides})


