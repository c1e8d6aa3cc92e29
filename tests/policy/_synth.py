"""Synthetic policy batches (the collated contract of docs/architecture.md) for the policy tests."""

from __future__ import annotations

import torch

TOKEN_DIM = 16


def make_cloud(n: int, gen: torch.Generator, grid_m: float = 0.01) -> torch.Tensor:
    """``n`` distinct points on a 1 cm grid inside a 0.3 m cube, ``(n, 3)`` metres (voxel centres)."""
    cells = torch.randperm(30**3, generator=gen)[:n]
    ijk = torch.stack([cells // 900, (cells // 30) % 30, cells % 30], -1).float()
    return (ijk + 0.5) * grid_m


def make_batch(
    counts: list[int],
    state_dim: int = 3,
    action_dim: int = 2,
    chunk: int = 4,
    seed: int = 0,
    keypoint: bool = False,
    n_tokens: int = 5,
) -> dict:
    gen = torch.Generator().manual_seed(seed)
    coords = [make_cloud(n, gen) for n in counts]
    coord = torch.cat(coords)
    feat = torch.cat([coord, torch.rand(coord.shape[0], 3, generator=gen)], 1)
    b = len(counts)
    if keypoint:
        # target: near a point of the cloud (+ an offset within the bins), Euler angles, gripper
        pick = torch.stack([c[torch.randint(len(c), (1,), generator=gen)] for c in coords])  # (B, 1, 3)
        xyz = pick + (torch.rand(b, 1, 3, generator=gen) - 0.5) * 0.1
        rot = (torch.rand(b, 1, 3, generator=gen) * 2 - 1) * 3.1
        grip = (torch.rand(b, 1, 1, generator=gen) > 0.5).float()
        action = torch.cat([xyz, rot, grip], -1)
    else:
        action = torch.randn(b, chunk, action_dim, generator=gen)
    pad = torch.zeros(action.shape[:2], dtype=torch.bool)
    if not keypoint and chunk > 1:
        pad[0, -1] = True
    lengths = torch.randint(2, n_tokens + 1, (b,), generator=gen)
    return {
        "coord": coord,
        "feat": feat,
        "offset": torch.cumsum(torch.tensor(counts), 0),
        "state": torch.randn(b, state_dim, generator=gen),
        "vlm_tokens": torch.randn(b, n_tokens, TOKEN_DIM, generator=gen),
        "vlm_mask": torch.arange(n_tokens)[None] < lengths[:, None],
        "instruction": [f"task {i}" for i in range(b)],
        "action": action,
        "action_is_pad": pad,
    }


def select(batch: dict, idx: list[int]) -> dict:
    """The sub-batch of samples ``idx`` (re-packing the clouds)."""
    starts = torch.cat([torch.zeros(1, dtype=torch.long), batch["offset"][:-1]])
    rows = torch.cat([torch.arange(int(starts[i]), int(batch["offset"][i])) for i in idx])
    counts = torch.tensor([int(batch["offset"][i] - starts[i]) for i in idx])
    out = {k: v[idx] for k, v in batch.items() if k in ("state", "vlm_tokens", "vlm_mask", "action", "action_is_pad")}
    out.update(coord=batch["coord"][rows], feat=batch["feat"][rows], offset=torch.cumsum(counts, 0),
               instruction=[batch["instruction"][i] for i in idx])
    return out
