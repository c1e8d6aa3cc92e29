"""Patch layout (flash rule) and serialized patch attention against a naive per-patch loop."""

from __future__ import annotations

import pytest
import torch

import pointact.ptv3.structure as structure
from pointact.ptv3 import Point, patch_attention, patch_partition


@pytest.fixture(params=[False, True], ids=["untrimmed", "trimmed"])
def trim_small_windows(request, monkeypatch) -> bool:
    """Run a test with the query trim off, then on for windows of any size (its pair floor at 0)."""
    if request.param:
        monkeypatch.setattr(structure, "QUERY_TRIM_MIN_PAIRS", 0)
    else:
        monkeypatch.setattr(structure, "QUERY_TRIM_MIN_SAVING", float("inf"))
    return request.param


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


def test_patch_attention_matches_naive_loop(trim_small_windows) -> None:
    counts, k, heads = [70, 20, 45], 32, 2
    point = _point(counts, seed=1)
    c = 8
    qkv = torch.randn(point.num_points, 3 * c, dtype=torch.float64)
    layout = point.patch_layout(0, k)
    assert (layout.query_trim is not None) == trim_small_windows  # tails of 70 and 45 points write 6 and 13
    out = patch_attention(qkv, layout, heads)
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


def test_block_gradcheck_float64(trim_small_windows) -> None:
    """Gradients through xCPE, patch gather/scatter (with overlap and padding), attention and MLP."""
    from pointact.ptv3 import Block

    point = _point([40, 9], seed=2)
    assert (point.patch_layout(1, 16).query_trim is not None) == trim_small_windows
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


def test_query_trim_leaves_out_only_the_overlap_queries(monkeypatch) -> None:
    """Tail patches (n > K, n mod K != 0) move last and attend with their last R = max(n mod K) queries;
    every output is the untrimmed one bit for bit, and the gradients agree to float rounding."""
    import dataclasses

    # the default pair floor keeps small windows untrimmed (the second call costs more than it saves)
    assert patch_partition(_point([70, 64, 20, 33]), 1, 32).query_trim is None
    big = patch_partition(_point([1100]), 0, 1024).query_trim  # 1024 - 76 query rows of 1024 keys saved
    assert big is not None and big.query_width == 76 and big.num_full == 1
    monkeypatch.setattr(structure, "QUERY_TRIM_MIN_PAIRS", 0)
    counts, k, c, heads = [70, 64, 20, 33], 32, 8, 2
    point = _point(counts, seed=4)
    layout = patch_partition(point, 1, k)
    trim = layout.query_trim
    assert trim is not None and trim.num_full == 6 and trim.query_width == 6  # tails write 6 (70) and 1 (33)
    assert trim.patch_batch.tolist() == [0, 0, 1, 1, 2, 3, 0, 3]  # full patches in order, then the tails
    rows = trim.output_rows(k)
    assert len(set(rows.tolist())) == point.num_points and int(rows.max()) < 6 * k + 2 * 6
    plain = dataclasses.replace(layout, query_trim=None)
    qkv = torch.randn(point.num_points, 3 * c, requires_grad=True)
    out, ref = patch_attention(qkv, layout, heads), patch_attention(qkv, plain, heads)
    assert torch.equal(out, ref)
    g = torch.randn_like(out)
    grad, grad_ref = (torch.autograd.grad((o * g).sum(), qkv)[0] for o in (out, ref))
    torch.testing.assert_close(grad, grad_ref, rtol=1e-5, atol=1e-6)
    # nothing to trim: multiples of K, or single patches
    assert patch_partition(_point([64, 96]), 0, 32).query_trim is None
    assert patch_partition(_point([20, 31]), 0, 32).query_trim is None
    # a saving under QUERY_TRIM_MIN_SAVING is not worth a second attention call
    assert patch_partition(_point([1023 + 1024]), 0, 1024).query_trim is None
