"""Patch layout (flash rule) and serialized patch attention against a naive per-patch loop."""

from __future__ import annotations

import torch

from pointact.ptv3 import Point, patch_attention, patch_partition


def _point(counts: list[int], seed: int = 0) -> Point:
    g = torch.Generator().manual_seed(seed)
    grids = []
    for n in counts:
        flat = torch.randperm(16**3, generator=g)[:n]
        grids.append(torch.stack([flat // 256, (flat // 16) % 16, flat % 16], 1))
    grid = torch.cat(grids)
    coord = grid.float() * 0.02 + 0.01
    offset = torch.cumsum(torch.tensor(counts), 0)
    point = Point.from_batch(coord, torch.zeros(grid.shape[0], 1), offset, 0.02, grid_coord=grid)
    return point.serialize(("z", "hilbert"))


def _naive_patches(n: int, k: int) -> list[tuple[list[int], list[int]]]:
    """(curve positions, positions written) per patch, straight from the rule."""
    if n <= k:
        return [(list(range(n)), list(range(n)))]
    out = []
    for start in range(0, n, k):
        if start + k <= n:
            out.append((list(range(start, start + k)), list(range(start, start + k))))
        else:
            out.append((list(range(n - k, n)), list(range(start, n))))
    return out


def test_layout_follows_flash_rule() -> None:
    counts, k = [70, 64, 20, 33], 32
    point = _point(counts)
    layout = patch_partition(point, 1, k)
    assert layout.width == k and layout.has_padding
    assert layout.patches_per_sample.tolist() == [3, 2, 1, 2]
    order = point.serialized_order[1]
    starts = [0, *torch.cumsum(torch.tensor(counts), 0).tolist()[:-1]]
    p = 0
    for b, n in enumerate(counts):
        for positions, written in _naive_patches(n, k):
            assert layout.patch_batch[p] == b
            valid = layout.valid[p]
            assert valid.sum() == len(positions)
            assert layout.index[p][valid].tolist() == order[[starts[b] + i for i in positions]].tolist()
            assert layout.index[p][layout.write[p]].tolist() == order[[starts[b] + i for i in written]].tolist()
            p += 1
    assert p == layout.num_patches
    # every point is written by exactly one slot, and point_slot points at it
    assert layout.write.sum() == point.num_points
    flat_index = layout.index.reshape(-1)
    assert torch.equal(flat_index[layout.point_slot], torch.arange(point.num_points))
    assert bool(layout.write.reshape(-1)[layout.point_slot].all())


def test_width_shrinks_to_largest_sample() -> None:
    point = _point([10, 25])
    layout = patch_partition(point, 0, 1024)
    assert layout.width == 25 and layout.num_patches == 2 and layout.has_padding
    full = patch_partition(_point([25]), 0, 1024)
    assert full.width == 25 and not full.has_padding and full.attn_mask() is None


def test_patch_attention_matches_naive_loop() -> None:
    counts, k, heads = [70, 20, 45], 32, 2
    point = _point(counts, seed=1)
    c = 8
    qkv = torch.randn(point.num_points, 3 * c, dtype=torch.float64)
    out = patch_attention(qkv, point.patch_layout(0, k), heads)
    expected = torch.zeros(point.num_points, c, dtype=torch.float64)
    order = point.serialized_order[0]
    starts = [0, *torch.cumsum(torch.tensor(counts), 0).tolist()[:-1]]
    hd = c // heads
    for b, n in enumerate(counts):
        for positions, written in _naive_patches(n, k):
            rows = order[[starts[b] + i for i in positions]]
            x = qkv[rows].view(len(positions), 3, heads, hd)
            q, kk, v = x[:, 0].transpose(0, 1), x[:, 1].transpose(0, 1), x[:, 2].transpose(0, 1)
            att = torch.softmax(q @ kk.transpose(1, 2) * hd**-0.5, -1) @ v  # (H, n, hd)
            res = att.transpose(0, 1).reshape(len(positions), c)
            keep = [positions.index(i) for i in written]
            expected[order[[starts[b] + i for i in written]]] = res[keep]
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)


def test_mean_over_patches() -> None:
    point = _point([70, 20])
    layout = patch_partition(point, 0, 32)
    y = torch.arange(layout.num_patches, dtype=torch.float32)[:, None]
    assert layout.mean_over_patches(y)[:, 0].tolist() == [1.0, 3.0]


def test_block_gradcheck_float64() -> None:
    """Gradients through xCPE, patch gather/scatter (with overlap and padding), attention and MLP."""
    from pointact.ptv3 import Block

    point = _point([40, 9], seed=2)
    block = Block(8, 2, patch_size=16, order_index=1).double()
    feat = torch.randn(point.num_points, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: block(point.with_feat(f)).feat, (feat,))


def test_grid_unpooling_formula() -> None:
    from pointact.ptv3 import GridPooling, GridUnpooling

    point = _point([50, 30], seed=3)
    point = point.with_feat(torch.randn(point.num_points, 4))
    pooled = GridPooling(4, 6, orders=("z",)).eval()(point)
    assert pooled.pooling_parent is point
    up = GridUnpooling(6, 4, 5)
    out = up(pooled)
    expected = up.proj_skip(point.feat) + up.proj(pooled.feat)[pooled.pooling_inverse]
    torch.testing.assert_close(out.feat, expected)
    assert torch.equal(out.grid_coord, point.grid_coord)
    assert torch.equal(pooled.grid_coord[pooled.pooling_inverse], point.grid_coord // 2)
